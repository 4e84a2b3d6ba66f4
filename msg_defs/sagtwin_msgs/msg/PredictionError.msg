# Relative prediction error at one horizon step: 100 * (yhat - y) / y.
std_msgs/Header header

uint32 horizon_step           # horizon step i the error refers to
float64 bearing_pressure_pct  # bearing pressure prediction error, percent of measured value
float64 motor_power_pct       # motor power prediction error, percent of measured value
