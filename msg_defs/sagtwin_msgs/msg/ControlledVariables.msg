# Controlled variables (CVs) of the SAG mill: what the expert system steers.
std_msgs/Header header

float64 bearing_pressure_kpa  # mill bearing (load-cell) pressure, kPa
float64 motor_power_kw        # mill motor power, kW
