# Tag map of the DCS bridge (sagtwin_ros/opcua/tag_map.py) for the DCS simulator `sagtwin dcs-sim`
# (sagtwin_ros/opcua/server.py: namespace urn:sagtwin:dcs-sim:mill = ns=2, string NodeIds SAG.*).
#
#     message value = raw DCS value * scale + offset          (scale default 1.0, offset 0.0)
#
# For a real DCS, copy this file and change node_id (as shown by the DCS's OPC UA browser, e.g.
# "ns=3;s=SAG1.BRG_PRESS.PV" or, independent of the namespace order, "nsu=<uri>;s=..."), scale
# and offset. Read fields are the ProcessSample paths; write fields are the twin's advisory outputs
# forecast.cv[i].<cv> (i = -1: end of the horizon) and advisory_limits.<limit>. Write bounds
# (min/max) are in the message's units; a value outside them is rejected and written nowhere.
# Writes are rate-limited per tag: at most one per period_s (wall clock, > 0); of the values that
# come within a period the newest is written when it ends, the others are dropped and counted.

sample_period_s: 5.0              # one sample per 5-s source-timestamp period (the DCS scan)

defaults:
  mode: subscription
  period_s: 0.1                   # subscription publishing interval, s (wall clock)

tags:
  # ---- controlled variables (CV)
  bearing_pressure:
    node_id: "ns=2;s=SAG.BearingPressure.PV"
    field: cv.bearing_pressure_kpa          # kPa
  motor_power:
    node_id: "ns=2;s=SAG.MotorPower.PV"
    field: cv.motor_power_kw
    scale: 1000.0                           # MW -> kW
  # ---- manipulated variables (MV)
  feed:
    node_id: "ns=2;s=SAG.Feed.PV"
    field: mv.feed_tph                      # t/h
  solids:
    node_id: "ns=2;s=SAG.Solids.PV"
    field: mv.solids_pct                    # % by mass
  speed:
    node_id: "ns=2;s=SAG.Speed.PV"
    field: mv.speed_rpm                     # rpm
  # ---- setpoints written by the expert system
  feed_sp:
    node_id: "ns=2;s=SAG.Feed.SP"
    field: sp.feed_sp_tph
  solids_sp:
    node_id: "ns=2;s=SAG.Solids.SP"
    field: sp.solids_sp_pct
  speed_sp:
    node_id: "ns=2;s=SAG.Speed.SP"
    field: sp.speed_sp_rpm
  # ---- state flags (Boolean tags)
  expert_online:
    node_id: "ns=2;s=SAG.Expert.Online"
    field: expert_online
  mill_running:
    node_id: "ns=2;s=SAG.Mill.Running"
    field: mill_running
  # ---- operator limits y^LIM: they change seldom, so they are polled
  bp_limit:
    node_id: "ns=2;s=SAG.BearingPressure.HiLimit"
    field: limits.bearing_pressure_limit_kpa
    mode: poll
    period_s: 0.5
  power_limit:
    node_id: "ns=2;s=SAG.MotorPower.HiLimit"
    field: limits.motor_power_limit_kw
    scale: 1000.0                           # MW -> kW
    mode: poll
    period_s: 0.5

  # ---- advisory outputs of the twin (written only when the bridge's write_enabled is true)
  bp_forecast_end:
    node_id: "ns=2;s=SAG.Advisory.BearingPressureForecast"
    field: forecast.cv[-1].bearing_pressure_kpa
    direction: write
    min: 0.0                                # kPa
    max: 10000.0
    period_s: 5.0                           # at most one write per 5 s (the newest value wins)
  power_forecast_end:
    node_id: "ns=2;s=SAG.Advisory.MotorPowerForecast"
    field: forecast.cv[-1].motor_power_kw
    direction: write
    scale: 1000.0                           # MW on the DCS, kW in the message
    min: 0.0                                # kW
    max: 30000.0
    period_s: 5.0
  bp_limit_advice:
    node_id: "ns=2;s=SAG.Advisory.BearingPressureLimit"
    field: advisory_limits.bearing_pressure_limit_kpa
    direction: write
    min: 5000.0                             # kPa
    max: 7500.0
    period_s: 5.0
  power_limit_advice:
    node_id: "ns=2;s=SAG.Advisory.MotorPowerLimit"
    field: advisory_limits.motor_power_limit_kw
    direction: write
    scale: 1000.0
    min: 15000.0                            # kW
    max: 22000.0
    period_s: 5.0
