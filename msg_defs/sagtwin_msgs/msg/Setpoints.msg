# Setpoints written by the expert system to the DCS loops of the MVs.
std_msgs/Header header

float64 feed_sp_tph    # feed rate setpoint, t/h
float64 solids_sp_pct  # solids setpoint, percent by mass
float64 speed_sp_rpm   # mill speed setpoint, rpm
