# Manipulated variables (MVs) of the SAG mill: the measured actuator values.
std_msgs/Header header

float64 feed_tph    # fresh ore feed rate, t/h (tonnes per hour)
float64 solids_pct  # solids content of the mill charge, percent by mass
float64 speed_rpm   # mill rotational speed, rpm
