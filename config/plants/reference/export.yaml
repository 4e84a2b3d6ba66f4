# The reference plant's historian export: its own tag names and units (a tag map, format of
# config/tags_example.yaml and `sagtwin prepare --tags`):
#
#     value_in_schema_unit = raw_value * scale + offset
#
# `sagtwin simulate --plant reference --export` writes raw = (value - offset) / scale under these
# column names; `--tags config/plants/reference/export.yaml` reads it back. This historian logs
# every schema column: the CVs and MVs, the expert's setpoints, both status flags and the limits.
# Pressure in psi, power in MW, speed in % of the critical speed of the 11.6 m mill:
#
#     N_c = 42.3 / sqrt(11.6 m) = 12.41971 rpm,  speed_rpm = pct_critical * 0.1241971
#
# (the same tag names as config/tags_example.yaml, which rounds the speed scale to 0.1242).

time:
  column: Timestamp                 # ISO 8601 UTC

columns:
  bearing_pressure_kpa: {column: SAG1_BRG_PRESS_PSI, scale: 6.894757}      # psi -> kPa
  motor_power_kw:       {column: SAG1_MOTOR_MW, scale: 1000.0}             # MW -> kW
  feed_tph:             {column: SAG1_FEED_TPH}                            # t/h
  solids_pct:           {column: SAG1_SOLIDS_PCT}                          # %
  speed_rpm:            {column: SAG1_SPEED_PCTCRIT, scale: 0.1241971}     # % of critical -> rpm
  feed_sp_tph:          {column: SAG1_FEED_SP}                             # t/h
  solids_sp_pct:        {column: SAG1_SOLIDS_SP}                           # %
  speed_sp_rpm:         {column: SAG1_SPEED_SP_PCTCRIT, scale: 0.1241971}  # % of critical -> rpm
  expert_online:        {column: SAG1_EXPERT_ON}                           # 1 = expert online
  mill_running:         {column: SAG1_RUNNING}                             # 1 = mill running
  bp_limit_kpa:         {column: SAG1_BRG_PRESS_HI_PSI, scale: 6.894757}   # psi -> kPa
  power_limit_kw:       {column: SAG1_POWER_HI_MW, scale: 1000.0}          # MW -> kW
