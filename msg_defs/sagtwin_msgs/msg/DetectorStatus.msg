# Result of one run of the model-drift detector for one CV.
std_msgs/Header header

string cv                # CV name, e.g. "bearing_pressure" or "motor_power"
uint32 m                 # size of the reference window, samples
uint32 m_d               # size of the recent (detection) window, samples
float64 p_correlation    # p-value of the correlation test, dimensionless (0..1)
float64 p_pdf            # p-value of the distribution (pdf) test, dimensionless (0..1)
float64 p_variance       # p-value of the variance test, dimensionless (0..1)
float64 p_mean           # p-value of the mean test, dimensionless (0..1)
bool rejected            # the model is rejected (drift detected)
bool insufficient_data   # too few valid samples to decide
uint32 valid_samples     # valid samples used, samples
