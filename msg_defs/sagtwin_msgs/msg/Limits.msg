# Operating limits of the CVs configured by the operators.
std_msgs/Header header

float64 bearing_pressure_limit_kpa  # upper bearing pressure limit, kPa
float64 motor_power_limit_kw        # upper motor power limit, kW
