# The large plant's historian export (a tag map: value_schema = raw * scale + offset; read it
# with `sagtwin prepare --tags config/plants/large/export.yaml`).
#
# This historian logs every schema column: the CVs and MVs, the expert's setpoints, both status
# flags and the expert's limits y^LIM. Pressure in MPa, power in kW, speed in rpm. The expert's
# status is logged as a "manual" flag (1 = expert off), hence scale -1 and offset 1.

time:
  column: TIMESTAMP                                                   # ISO 8601 UTC

columns:
  bearing_pressure_kpa: {column: SAG2_TRUNNION_BP, scale: 1000.0}      # MPa -> kPa
  motor_power_kw:       {column: SAG2_GMD_POWER}                       # kW
  feed_tph:             {column: SAG2_FEED_RATE}                       # t/h
  solids_pct:           {column: SAG2_MILL_SOLIDS}                     # %
  speed_rpm:            {column: SAG2_GMD_SPEED}                       # rpm
  feed_sp_tph:          {column: SAG2_FEED_RATE_SP}                    # t/h
  solids_sp_pct:        {column: SAG2_MILL_SOLIDS_SP}                  # %
  speed_sp_rpm:         {column: SAG2_GMD_SPEED_SP}                    # rpm
  expert_online:        {column: SAG2_EXPERT_MANUAL, scale: -1.0, offset: 1.0}  # 1 = manual
  mill_running:         {column: SAG2_MILL_RUN}                        # 1 = running
  bp_limit_kpa:         {column: SAG2_TRUNNION_BP_HI, scale: 1000.0}   # MPa -> kPa
  power_limit_kw:       {column: SAG2_GMD_POWER_HI}                    # kW
