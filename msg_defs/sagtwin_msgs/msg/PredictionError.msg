# Relative prediction error of one instant at one horizon step: 100 * (yhat - y) / y.
# header.stamp = time of the 30-s instant the prediction is for (the measured one).
std_msgs/Header header

uint32 horizon_step           # horizon step i the error refers to (1 = 30 s ahead)
string mode                   # "plant_only" (mill model fed the measured MVs) or "closed_loop"
float64 bearing_pressure_pct  # bearing pressure prediction error, percent of measured (NaN = none)
float64 motor_power_pct       # motor power prediction error, percent of measured (NaN = none)
ControlledVariables measured  # the measured CVs of the instant (30-s median), kPa / kW
ManipulatedVariables measured_mv  # the measured MVs of the instant (30-s median), t/h / % / rpm
uint32 model_version          # version of the mill model that made the prediction
string note                   # why the errors are NaN (refused forecast, dropout); empty if valid
string validity               # "" = within the model's validity; else the category (see Forecast):
                              # the detector keeps such an error out of its tests
