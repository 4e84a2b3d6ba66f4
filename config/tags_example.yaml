# Example tag map for `sagtwin prepare --tags config/tags_example.yaml`.
#
# Maps a plant historian export (its own column names and units) onto the sagtwin schema:
#
#     value_in_schema_unit = raw_value * scale + offset        (scale default 1.0, offset 0.0)
#
# Schema columns not listed here are looked up under their own names (e.g. a column "mill_running"
# in the export). A column listed here must exist in the export; the file's other columns are
# ignored. Keys: `time: {column}` and `columns: {schema_name: {column, scale, offset}}`.
#
# This example is a 38-ft (11.6 m inside liners) SAG mill whose historian stores the bearing
# pressure in psi, the motor power in MW and the mill speed in % of critical speed:
#
#     critical speed  N_c = 42.3 / sqrt(D) = 42.3 / sqrt(11.6 m) = 12.42 rpm
#     speed_rpm = pct_critical / 100 * 12.42 = pct_critical * 0.1242
#
# (for another mill, recompute 0.1242 from its effective inside diameter D, in metres).

time:
  column: Timestamp                 # ISO 8601 UTC (2026-01-01T00:00:05Z) or epoch seconds

columns:
  # ---- controlled variables (CV)
  bearing_pressure_kpa:             # y1, kPa
    column: SAG1_BRG_PRESS_PSI
    scale: 6.894757                 # psi -> kPa
  motor_power_kw:                   # y2, kW
    column: SAG1_MOTOR_MW
    scale: 1000.0                   # MW -> kW

  # ---- manipulated variables (MV)
  feed_tph:                         # u1, fresh feed belt scale, t/h
    column: SAG1_FEED_TPH
    scale: 1.0
    offset: 0.0
  solids_pct:                       # u2, feed solids, % by mass
    column: SAG1_SOLIDS_PCT
  speed_rpm:                        # u3, rpm
    column: SAG1_SPEED_PCTCRIT
    scale: 0.1242                   # % of critical speed -> rpm (12.42 rpm critical)

  # ---- setpoints written by the expert system (optional: needed by the regulatory model only)
  feed_sp_tph:
    column: SAG1_FEED_SP
  solids_sp_pct:
    column: SAG1_SOLIDS_SP
  speed_sp_rpm:
    column: SAG1_SPEED_SP_PCTCRIT
    scale: 0.1242                   # % of critical speed -> rpm

  # ---- status flags, 1 = on (optional: a missing flag skips its filter criterion)
  expert_online:
    column: SAG1_EXPERT_ON
  mill_running:
    column: SAG1_RUNNING

  # ---- the expert's upper limits y^LIM (optional)
  bp_limit_kpa:
    column: SAG1_BRG_PRESS_HI_PSI
    scale: 6.894757                 # psi -> kPa
  power_limit_kw:
    column: SAG1_POWER_HI_MW
    scale: 1000.0                   # MW -> kW
