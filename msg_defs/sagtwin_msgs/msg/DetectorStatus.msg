# State of the disturbance detector of one CV at one instant (paper Algorithm 1).
# header.stamp = time of the instant whose prediction error was tested.
std_msgs/Header header

string cv                  # CV column, "bearing_pressure_kpa" or "motor_power_kw"
uint32 m                   # counter M: consecutive instants with at least one test rejecting
uint32 m_d                 # threshold M_D: a retrain is requested when M > M_D
float64 error_pct          # prediction error tested, percent of the measured value (NaN = dropout)
float64 p_correlation      # p-value of the error-correlation test (Fisher z), 0..1 (NaN = not run)
float64 p_pdf              # p-value of the two-sample Kolmogorov-Smirnov test, 0..1
float64 p_variance         # p-value of the variance test, 0..1
float64 p_mean             # p-value of Welch's t-test on the mean, 0..1
string[] tests_rejected    # names of the tests that rejected at significance alpha
bool retrain_requested     # this instant asked narx_plant for a retrain
bool retrain_pending       # a retrain was requested and its outcome is not yet known
bool insufficient_data     # too few valid samples in the window: no test was run
bool skipped               # the error was NaN/Inf (sensor dropout): skipped and counted
uint32 valid_samples       # valid samples in the window N_D, instants
uint32 nan_count           # NaN errors skipped since start, instants
string[] sensor_faults      # suspected sensor faults ("<signal> <kind>: <why>", kind frozen, spikes or
                           # noise): while any is, the instant is skipped and no retrain is requested
float64 cusum              # CUSUM statistic max(S+, S-) of the errors standardised by the training
                           # errors T, sigmas (NaN = the CUSUM is off)
float64 cusum_h            # its threshold h, sigmas (NaN = off): S > h locates a lasting bias
bool change_located        # the CUSUM excursion that crossed h is still open (a change located)
uint32 instants_since_change  # instants since the located change point (0 = none); a retrain waits
                           # until N_E instants have passed since it and trains on them only
