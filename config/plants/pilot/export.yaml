# The pilot plant's historian export (a tag map: value_schema = raw * scale + offset; read it
# with `sagtwin prepare --tags config/plants/pilot/export.yaml`).
#
# This historian logs only the time, the two CVs and the three MVs: no setpoints (the load loop
# writes the feed setpoint inside the DCS), no expert-online or mill-running flags, no limits.
# Its SCADA names the tags in words with the unit, pressure in bar, power in kW, speed in rpm.
# The speed is the fixed-speed drive's constant speed.

time:
  column: Time UTC                               # ISO 8601 UTC

columns:
  bearing_pressure_kpa: {column: ML-101 Bearing Pressure (bar), scale: 100.0}   # bar -> kPa
  motor_power_kw:       {column: ML-101 Motor Power (kW)}                      # kW
  feed_tph:             {column: CV-100 Fresh Feed (t/h)}                      # t/h (belt scale)
  solids_pct:           {column: ML-101 Feed Solids (%)}                       # % by mass
  speed_rpm:            {column: ML-101 Speed (rpm)}                           # rpm (constant)
