# Automatic disturbance detection (paper section 2.3, Algorithm 1): one detector per CV
# (bearing pressure, motor power). See sagtwin_ros/detector.py for the tests and their semantics.
#
# At each 30-s instant the detector compares the window P of the last n_d valid prediction errors
# (percent, 100 (yhat - y) / y) with the training errors T through four two-sided tests at
# significance alpha: error correlation with each explanatory variable (Fisher z, Bonferroni over
# the variables), PDF (two-sample Kolmogorov-Smirnov, asymptotic method of scipy's ks_2samp),
# variance (F-test or Brown-Forsythe) and mean (Welch's t-test), with the corrections of the keys
# correlation_reference and serial_correction below. Counter: M = 0 when no test
# rejects, M + 1 otherwise; M > M_D signals a retrain on the last N_E = M_D + n_e_plus instants.
#
# Every key is required (copy this file and edit it for --config). Counts are in 30-s instants.

n_d: 30                 # instants, window size N_D (valid instants; the paper uses 30 = 15 min)
alpha: 0.01             # probability, significance of each two-sided test (0.05 is the other usual
                        # choice; with 4 tests an instant rejects by chance with probability <= 4 alpha)
min_valid: 20           # instants, fewer valid samples than this in the window -> "insufficient
                        # data": no test, M unchanged, never a retrain (NaN/Inf inputs are skipped)
horizon_step: 1         # instants ahead (1 = 30 s .. 5 = 2.5 min): whose prediction errors feed the
                        # detector; must be within the twin's forecast horizon
error_mode: plant_only  # whose errors: "plant_only" (the NARX fed the measured MVs: the mill model,
                        # the only model that is retrained) or "closed_loop" (the whole twin: expert ->
                        # regulatory -> NARX; a disturbance of the measured CVs then also shows up as
                        # expert-model mismatch, e.g. power retrains in liner_wear_1m)
n_e_plus: 60            # instants, N_E^+ >= 0: extra data of the retraining horizon N_E = M_D + N_E^+
variance_test: f        # "f": F-test s_P^2 / s_T^2 (exact for normal errors); "brown_forsythe":
                        # Levene's test about the medians, robust to heavy-tailed errors
correlation_reference: windows
                        # null law of the correlation test's atanh(r_P): "windows" = median and
                        # 1.4826 MAD of atanh(r) over every window of n_d consecutive training errors
                        # (accounts for the CV's measurement noise, which the error carries with a
                        # minus sign, and for serial correlation; needs >= 11 n_d - 1 training rows);
                        # "global" = classical Fisher z against the global r_T, variance
                        # 1/(n_P-3) + 1/(n_T-3) (rejects most windows of real twin errors)
serial_correction: true # true: Welch's t-test and the KS law use the effective window size
                        # n_eff = n / (1 + 2 sum_k (1 - k/n) rho_k), rho_k the training errors'
                        # autocorrelation at lags 1..n-1; false: the iid tests (n_eff = n)

explanatory:            # explanatory variables whose correlation with the error is tested
  - cv                  # the measured value of the detector's own CV: bearing_pressure_kpa (kPa)
                        # for the bearing-pressure detector, motor_power_kw (kW) for the power one
  - feed_tph            # t/h, fresh feed (tonnage) u1
  - solids_pct          # %, feed solids u2
  - speed_rpm           # rpm, mill speed u3

m_d:                    # instants, retrain threshold M_D per CV; null = calibrate it with
                        # Algorithm 1 on the nominal test errors (the paper found 103 and 181)
  bearing_pressure_kpa: null
  motor_power_kw: null

# Calibration beyond the finite nominal set (sagtwin calibrate). Algorithm 1 puts M_D one above the
# longest run of rejections of the nominal test set; a deployment many times longer sees longer runs
# (M_D 40 / 170 from 16,853 test instants was exceeded 5 / 3 times in 30 simulated days). The upper
# tail of the nominal run lengths is fitted as geometric (a long run continues one more instant with
# a constant probability q: peaks over threshold with shape 0) and M_D = max(Algorithm 1's M_D, the
# smallest M_D whose expected false requests per false_alarm_horizon instants are <= the target).
# The training errors are not used as extra nominal data: they are the reference T itself, so the
# detector rejects far less on them (3.5 % / 6.8 % of instants vs 11.4 % / 17.3 % on the test set).
false_alarm_target: 0.1 # expected false retrain requests per horizon (0.1: one in ~300 days); null =
                        # Algorithm 1 alone
false_alarm_horizon: 86400  # instants, the horizon of that target (86,400 = 30 days of 30-s instants)
tail_fraction: 0.1      # fraction, upper part of the nominal runs the tail is fitted on (the upper
                        # 10 % of the sample: DuMouchel's 1983 rule; at least 10 runs)
reset_after_invalid: 20 # instants: online, after this many consecutive instants without a valid
                        # error (a stop, an outage, a manual period: 10 min) the counters M and the
                        # windows restart (the errors before and after are not one run); 0 = never
sensor_faults: true     # check the measured signals for sensor faults (a frozen value, a spike train,
                        # a noise-level change; thresholds from the training data): while one is
                        # suspected its instants stay out of the tests and of retraining, and the
                        # detector's status names it (sensor_faults); false = off
cusum: true             # beside Algorithm 1 (beyond the paper): Page's two-sided CUSUM of the errors
                        # standardised by the training errors T (z = (e - median) / robust sigma):
                        # S+ = max(0, S+ + z - k), S- = max(0, S- - z - k). S > h locates a lasting bias
                        # and its change point (where the excursion began); any retrain request
                        # (Algorithm 1's or the CUSUM's) then waits until N_E instants have passed
                        # since the change point and retrains on them only, never across the onset;
                        # a bias that goes away first asks for nothing. false = the paper alone
cusum_k: 0.75           # sigmas of T, the allowance k (half the smallest shift worth finding)
cusum_clip: 4.0         # sigmas, z is clipped to +-cusum_clip (one spike adds at most clip - k)
cusum_h:                # sigmas, threshold h per CV; null = calibrated with M_D (sagtwin calibrate):
                        # the larger of the largest nominal excursion and the level whose expected
                        # false alarms per false_alarm_horizon meet false_alarm_target (exponential
                        # tail of the nominal excursion maxima)
  bearing_pressure_kpa: null
  motor_power_kw: null
max_m_d_windows: 20     # windows N_D: calibrate refuses (stores nothing) an M_D above 20 x n_d = 600
                        # instants (5 h of consecutive rejections before a retrain): such a "nominal"
                        # test set holds a transient or a disturbance, or the model does not fit it

# Retrain gate (sagtwin_ros/scenarios.py retrain_narx): the candidate is fitted on the window minus
# its held-out tail, and replaces the live model only if a one-sided Diebold-Mariano test (Newey-West
# HAC variance, Harvey-Leybourne-Newbold correction, Student t) finds its per-instant loss (squared
# percent errors, each CV weighted by 1 / the live model's MSE on the fitting part) significantly
# lower on the tail. A raw "lower sum of RMSEs" accepted a candidate that had only learnt a nominal
# window's local bias (72 of 78 nominal requests in a 30-day soak), which made the later errors worse.
# The ROS tracking node calls retrain_narx with its defaults: keep these values equal to them
# (RETRAIN_ALPHA, RETRAIN_HOLDOUT, RETRAIN_MIN_HOLDOUT) or pass them there too.
retrain_alpha: 0.05     # probability, significance of the gate's one-sided test
retrain_holdout: 0.25   # fraction of the retraining window N_E held out for the gate
retrain_min_holdout: 30 # instants, at least this many held out (one detector window N_D: 25
                        # instants, 25 % of N_E = 100, cannot tell a persistent change from a drift)

# Nominal data of calibration (sagtwin calibrate). "held_out": the test set and every run of the
# prepared history (pool.csv) the mill model was not fitted on and that is not train.csv (the parts
# narx.max_instants left out), each a segment on which the detector starts afresh; their errors are
# out of sample like the test set's. A test set of a few days under-covers a deployment of months
# (one test set of 2.4 days gave M_D 39 / 64; a 30-day soak then reached M 40 / 65). "test": the
# test set alone (the paper).
calibration_data: held_out
calibration_max_instants: 100000  # instants, at most this many nominal instants (test set first)
