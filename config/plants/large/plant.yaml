# The large plant: a 42-ft class SAG mill (12.5 m inside liners, 932 m3, 24.8 MW gearless
# variable-speed drive, 4,000 t/h) under its own fuzzy expert system (expert.yaml in this
# folder: the same engine and rule structure as the reference's, retuned for this mill). Its
# historian logs every column (CVs, MVs, the expert's setpoints, both flags, the limits) under
# its own names and units (export.yaml). Units in the comments (schema units: kPa, kW, t/h, %,
# rpm); times in seconds unless named _h/_days/_min.
#
# Nominal point (an exact steady state of the calibrated mill, see `nominal`):
#   motor power 24,800 kW, bearing pressure 5,400 kPa (at half liner wear), feed 4,000 t/h,
#   solids 72 %, speed 9.0 rpm (75.2 % of the critical 11.96 rpm), filling J_T 0.300.
#
# Every absolute number below is this mill's own; keys left out would follow the nominal point
# (sagtwin_ros/plant/defaults.py).

controller:
  kind: expert
  rules: expert.yaml             # this mill's rule base (relative to this folder)

sample_s: 5                      # historian and DCS sampling period, s
start_time: "2026-01-01T00:00:00Z"
warmup_h: 6                      # simulated before the first recorded sample (discarded), h

# Mechanistic mill (le Roux et al. 2013, scaled to a 42-ft class mill).
mill:
  diameter_m: 12.5               # inside liners (42-ft shell); critical speed 42.3/sqrt(D) = 11.96 rpm
  v_mill: 932.0                  # m3 with new liners (12.5 m x 7.6 m)
  liner_volume_gain: 0.03        # fraction of volume gained at full liner wear
  alpha_f: 0.055                 # fines fraction of the feed
  alpha_r: 0.465                 # rock fraction of the feed (nominal)
  eps_sv: 0.6
  alpha_p: 1.0
  alpha_phif: 0.01
  d_pv: 2.0                      # power loss with filling (le Roux 0.5; larger for a power-load slope)
  d_ps: 0.5
  chi_p: 0.0
  v_pmax_nominal: 0.38           # filling at maximum power
  v_pmax_speed_slope: -0.5       # d v_Pmax / d(fraction of critical)
  phi_pmax: 0.57
  d_s: 3.2                       # t/m3
  d_b: 7.85                      # t/m3
  liner_breakage_loss: 0.2       # phi_r rises 20 % at full liner wear
  m_shell_t: 1000.0              # t
  m_liner_new_t: 640.0           # t
  liner_mass_loss: 0.35          # fraction of liner mass worn away at the end of life
  brg_offset_kpa: 0.0
  min_rotating_rpm: 0.5          # below it the charge does not tumble

# Nominal point: an exact steady state after calibration of V_V, P_max, phi_r, phi_f, phi_b.
nominal:
  feed_tph: 4000.0               # t/h
  solids_pct: 72.0               # % by mass (water 1,556 m3/h)
  speed_rpm: 9.0                 # rpm
  power_kw: 24800.0              # kW
  bearing_pressure_kpa: 5400.0   # kPa
  ball_feed_tph: 4.0             # t/h (1 kg/t)
  x_mw: 40.0                     # m3
  x_mr: 100.0                    # m3
  x_mb: 112.0                    # m3
  fines_fraction: 0.30
  liner_wear: 0.5

# The plant's physical critical limits (sagtwin_ros/plant/critical.py), apart from the expert's
# adjustable limits y^LIM (its tuning, in `limits` below). Set from the mill's physics and equipment,
# never from a supervisor's results. Critical time is the share of running time above either.
critical:
  # overload: the pressure at the power peak (filling J_T = v_Pmax), 5,854 kPa at the nominal speed
  # and the calibration liner wear (new liners 6,032, fully worn 5,675: the liner mass moves it)
  bearing_pressure_kpa: 5850
  motor_power_kw: 28000           # drive rating, kW (a 28 MW drive: the nominal 24,800 kW is 89 % of it; the power peak at nominal speed is 27,239 kW)

# DCS regulatory layer (velocity-form PI, output saturation and rate limit).
dcs:
  feed:                          # feeders -> conveyor (transport delay) -> belt scale -> mill
    kc: 0.35                     # (t/h command) / (t/h error)
    ti_s: 60.0
    out_min: 0.0                 # t/h
    out_max: 5200.0              # t/h, feeder capacity
    rate_max: 15.0               # (t/h)/s
    feeder_lag_s: 12.0
    transport_delay_s: 120.0     # conveyor
  water:                         # mill-inlet water valve, reverse acting on solids %
    kc: -24.0                    # (m3/h) / %
    ti_s: 20.0
    out_min: 150.0               # m3/h
    out_max: 2800.0              # m3/h
    rate_max: 12.0               # (m3/h)/s
    valve_lag_s: 8.0
  speed:                         # gearless drive: setpoint ramp, PI, motor
    kc: 0.8
    ti_s: 10.0
    out_min: 0.0                 # rpm
    out_max: 9.9                 # rpm
    rate_max: 0.05               # rpm/s on the drive command
    ramp_rpm_per_min: 0.25       # setpoint ramp limit
    motor_lag_s: 8.0
    coast_s: 30.0                # time constant of a coasting stop

# Ore and liner disturbances.
ore:
  regime_mean_h: 24.0            # mean duration of an ore regime (exponential)
  blend_h: 1.5                   # stockpile blending: first-order smoothing of regime steps
  hardness_levels: [0.92, 1.0, 1.08, 1.18]       # multipliers of phi_r and phi_f
  hardness_weights: [0.2, 0.4, 0.3, 0.1]
  hardness_walk_std: 0.03        # relative, Ornstein-Uhlenbeck
  hardness_walk_tau_h: 3.0
  rock_fraction_levels: [0.42, 0.48, 0.54]       # feed size (coarse feed -> more rocks)
  rock_fraction_weights: [0.3, 0.4, 0.3]
  rock_fraction_walk_std: 0.02
  rock_fraction_walk_tau_h: 1.0
liner:
  life_days: 150.0               # wear goes 0 -> 1 over a liner's life
  initial_wear: 0.4
  change_h: 48.0                 # planned stop for a liner change

# Events (Poisson arrivals; durations lognormal with the given median and 90th percentile).
events:
  trip:           {per_day: 0.15, median_min: 60,  p90_min: 300}   # unplanned mill stop
  manual:         {per_day: 0.25, median_min: 60,  p90_min: 300}   # expert offline, operator holds
  starvation:     {per_day: 0.3,  median_min: 60,  p90_min: 200}   # ore availability drops
  valve_fault:    {per_day: 0.1,  median_min: 25,  p90_min: 60}    # water valve fails open
  comm_outage:    {per_day: 0.1,  median_min: 10,  p90_min: 40}    # historian rows missing
  stuck_sensor:   {per_day: 0.1,  median_min: 8,   p90_min: 30}    # one sensor frozen
  restart_manual_min: 60         # after every stop the operator brings the mill up in manual
  ramp_down_min: 45              # before a liner change the operator ramps the feed down
  starvation_tph: [1400.0, 3500.0]  # available ore during starvation, t/h (uniform)
  operator_feed_sp_tph: 3500.0   # where the operator's restart ramp ends, t/h

# The operator while the expert is offline (manual): coarse feed moves on the bearing pressure.
operator:
  period_min: 5                  # min between moves
  cut_tph: 200.0                 # feed setpoint cut when the pressure is above its limit, t/h
  raise_tph: 150.0               # raise when the pressure is well below the limit, t/h
  raise_below_kpa: 350.0         # "well below": this far under the limit, kPa
  follow_tph: 150.0              # raise only while the feed is within this of its setpoint, t/h
  feed_sp_range_tph: [2200.0, 4800.0]
  restart_feed_tph: 1500.0       # first feed setpoint after a stop, t/h
  restart_ramp_tph_per_min: 60.0 # (t/h)/min
  restart_solids_pct: 70.0       # %
  restart_speed_rpm: 8.6         # rpm
  ramp_down_to_tph: 1500.0       # feed setpoint reached at a planned stop, t/h

# The adjustable limits y^LIM, changed by the operators from time to time.
limits:
  change_per_day: 0.4
  bearing_pressure_kpa: [5550.0, 5650.0, 5750.0]  # kPa
  motor_power_kw: [26000.0, 26500.0, 27000.0]     # kW

# Sensors: white noise (std), a power fluctuation from charge motion (AR(1)), spikes, dropouts.
sensors:
  noise_std:
    bearing_pressure_kpa: 7.0    # kPa
    motor_power_kw: 60.0         # kW
    feed_tph: 30.0               # t/h (belt scale)
    water_m3h: 7.0               # m3/h (flow meter; solids % is computed from feed and water)
    speed_rpm: 0.004             # rpm
  power_fluctuation_std_kw: 70.0
  power_fluctuation_tau_s: 15.0
  spike_prob: 0.0002             # per sample and sensor
  spike_size: [0.03, 0.15]       # relative, either sign
  dropout_prob: 0.0005           # per sample and sensor (NaN)
  solids_min_flow_tph: 1.5       # solids % only above this feed + water, t/h
