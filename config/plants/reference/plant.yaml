# The reference plant: the default simulated "real process", an expert-controlled industrial SAG
# mill (38-ft class, 11.6 m inside liners, 700 m3, variable-speed drive) and its historian.
# Used by `sagtwin simulate` (--plant reference, the default), `make run`, soak, the physics
# scenarios and dcs-sim. Units are in the comments; times in seconds unless named _h/_days.
#
# Nominal point (an exact steady state of the calibrated mill, see `nominal`):
#   motor power 18,500 kW, bearing pressure 6,000 kPa (at half liner wear), feed 2,700 t/h,
#   solids 75 %, speed 9.3 rpm (74.9 % of the critical 12.42 rpm), filling J_T 0.306.
#
# Keys marked "default: ..." may be left out: they then follow the nominal point with the same
# ratio as here (sagtwin_ros/plant/defaults.py); this file states every one explicitly.

# The plant's supervisory control: its fuzzy expert system (rule base relative to this folder).
controller:
  kind: expert
  rules: ../../expert.yaml

sample_s: 5                      # historian and DCS sampling period, s
start_time: "2026-01-01T00:00:00Z"
warmup_h: 6                      # simulated before the first recorded sample (discarded), h

# Mechanistic mill (le Roux et al. 2013, scaled to a 40-ft class mill). See sagtwin_ros/plant/mill.py.
mill:
  diameter_m: 11.6               # inside liners; critical speed 42.3/sqrt(D) = 12.42 rpm
  v_mill: 700.0                  # m3 with new liners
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
  v_pmax_speed_slope: -0.5       # d v_Pmax / d(fraction of critical); Hulbert gives about -2.2 for his mill
  phi_pmax: 0.57
  d_s: 3.2                       # t/m3
  d_b: 7.85                      # t/m3
  liner_breakage_loss: 0.2       # phi_r rises 20 % at full liner wear
  m_shell_t: 750.0               # t
  m_liner_new_t: 480.0           # t
  liner_mass_loss: 0.35          # fraction of liner mass worn away at the end of life
  brg_offset_kpa: 0.0
  min_rotating_rpm: 0.5          # below it the charge does not tumble (default 0.054 x nominal speed)

# Nominal point: an exact steady state after calibration of V_V, P_max, phi_r, phi_f, phi_b.
# The first five keys are required (the mill's own); the others default to the ratios used here.
nominal:
  feed_tph: 2700.0
  solids_pct: 75.0
  speed_rpm: 9.3
  power_kw: 18500.0
  bearing_pressure_kpa: 6000.0
  ball_feed_tph: 2.7
  x_mw: 30.0                     # m3
  x_mr: 75.0                     # m3
  x_mb: 84.0                     # m3
  fines_fraction: 0.30
  liner_wear: 0.5

# The plant's physical critical limits (sagtwin_ros/plant/critical.py), apart from the expert's
# adjustable limits y^LIM (its tuning, in `limits` below). Set from the mill's physics and equipment,
# never from a supervisor's results. Critical time is the share of running time above either.
critical:
  # overload: the pressure at the power peak (filling J_T = v_Pmax), 6,469 kPa at the nominal speed
  # and the calibration liner wear (new liners 6,666, fully worn 6,271: the liner mass moves it)
  bearing_pressure_kpa: 6470
  motor_power_kw: 21000           # drive rating, kW (a 21 MW drive: the nominal 18,500 kW is 88 % of it; the power peak at nominal speed is 20,041 kW, at the top speed of 10.2 rpm up to 22 MW)

# DCS regulatory layer (velocity-form PI, output saturation and rate limit).
dcs:
  feed:                          # feeder -> conveyor (transport delay) -> belt scale -> mill
    kc: 0.35                     # (t/h command) / (t/h error)
    ti_s: 60.0
    out_min: 0.0                 # t/h
    out_max: 3600.0              # t/h, feeder capacity
    rate_max: 10.0               # (t/h)/s
    feeder_lag_s: 10.0
    transport_delay_s: 90.0      # conveyor
  water:                         # mill-inlet water valve, reverse acting on solids %
    kc: -15.0                    # (m3/h) / %
    ti_s: 20.0
    out_min: 100.0               # m3/h
    out_max: 1800.0              # m3/h
    rate_max: 8.0                # (m3/h)/s
    valve_lag_s: 8.0
  speed:                         # VSD: setpoint ramp, PI, motor (a fixed-speed drive: {fixed: true, coast_s})
    kc: 0.8
    ti_s: 10.0
    out_min: 0.0                 # rpm
    out_max: 10.2                # rpm
    rate_max: 0.05               # rpm/s on the drive command
    ramp_rpm_per_min: 0.3        # setpoint ramp limit
    motor_lag_s: 6.0
    coast_s: 25.0                # time constant of a coasting stop

# Ore and liner disturbances.
ore:
  regime_mean_h: 30.0            # mean duration of an ore regime (exponential)
  blend_h: 1.0                   # stockpile blending: first-order smoothing of regime steps
  hardness_levels: [0.95, 1.05, 1.12, 1.20]      # multipliers of phi_r and phi_f
  hardness_weights: [0.25, 0.40, 0.25, 0.10]
  hardness_walk_std: 0.03        # relative, Ornstein-Uhlenbeck
  hardness_walk_tau_h: 3.0
  rock_fraction_levels: [0.40, 0.465, 0.53]      # feed size (coarse feed -> more rocks)
  rock_fraction_weights: [0.3, 0.4, 0.3]
  rock_fraction_walk_std: 0.02
  rock_fraction_walk_tau_h: 1.0
liner:
  life_days: 120.0               # wear goes 0 -> 1 over a liner's life
  initial_wear: 0.3
  change_h: 36.0                 # planned stop for a liner change

# Events (Poisson arrivals; durations lognormal with the given median and 90th percentile).
events:
  trip:           {per_day: 0.2,  median_min: 60,  p90_min: 300}   # unplanned mill stop
  manual:         {per_day: 0.3,  median_min: 60,  p90_min: 300}   # expert offline, operator holds
  starvation:     {per_day: 0.35, median_min: 60,  p90_min: 200}   # ore availability drops
  valve_fault:    {per_day: 0.12, median_min: 25,  p90_min: 60}    # water valve fails open
  comm_outage:    {per_day: 0.12, median_min: 10,  p90_min: 40}    # historian rows missing
  stuck_sensor:   {per_day: 0.10, median_min: 8,   p90_min: 30}    # one sensor frozen
  restart_manual_min: 45         # after every stop the operator brings the mill up in manual
  starvation_tph: [900.0, 2400.0]  # available ore during starvation, t/h (default [0.33, 0.89] x feed)
  operator_feed_sp_tph: 2400.0   # where the operator's restart ramp ends, t/h (default 0.89 x feed)
  # Optional, off here: `planned_stop: {per_day, median_min, p90_min}` (maintenance stops),
  # `ramp_down_min: M` (the operator ramps the feed down to operator.ramp_down_to_tph over M min
  # before every planned stop, liner changes included) and `stuck_sensor: {..., sensors: [...]}`
  # (the sensors that can stick; default all five).

# The operator while the expert is offline (manual): coarse feed moves on the bearing pressure.
# Every default follows the nominal point (feed 2,700 t/h, pressure 6,000 kPa, speed 9.3 rpm).
operator:
  period_min: 5                  # min between moves
  cut_tph: 150.0                 # feed setpoint cut when the pressure is above its limit, t/h (default 0.056 x feed)
  raise_tph: 100.0               # raise when the pressure is well below the limit, t/h (default 0.037 x feed)
  raise_below_kpa: 400.0         # "well below": this far under the limit, kPa (default 0.067 x pressure)
  follow_tph: 100.0              # raise only while the feed is within this of its setpoint, t/h (default 0.037 x feed)
  feed_sp_range_tph: [1500.0, 3400.0]  # the operator's feed setpoints, t/h (default [0.56, 1.26] x feed)
  # after a stop: the first setpoints, then a feed ramp up to events.operator_feed_sp_tph
  restart_feed_tph: 1000.0       # t/h (default 0.37 x feed)
  restart_ramp_tph_per_min: 50.0 # (t/h)/min (default 0.0185 x feed per min)
  restart_solids_pct: 74.0       # % (default nominal solids - 1)
  restart_speed_rpm: 9.0         # rpm (default 0.968 x nominal speed; a fixed-speed drive: nominal)
  ramp_down_to_tph: 1000.0       # feed setpoint reached at a planned stop (events.ramp_down_min), t/h (default 0.37 x feed)

# The adjustable limits y^LIM, changed by the operators from time to time.
limits:
  change_per_day: 0.5
  bearing_pressure_kpa: [6200.0, 6300.0, 6400.0]   # kPa (default [1.033, 1.05, 1.067] x pressure)
  motor_power_kw: [19500.0, 20000.0, 20500.0]      # kW (default [1.054, 1.081, 1.108] x power)

# Sensors: white noise (std), a power fluctuation from charge motion (AR(1)), spikes, dropouts.
# Noise defaults follow each signal's nominal value with the ratios used here.
sensors:
  noise_std:
    bearing_pressure_kpa: 6.0    # kPa (default 0.001 x pressure)
    motor_power_kw: 40.0         # kW (default 0.0022 x power)
    feed_tph: 20.0               # t/h (belt scale; default 0.0074 x feed)
    water_m3h: 4.0               # m3/h (flow meter; solids % is computed from feed and water; default 0.0044 x water)
    speed_rpm: 0.004             # rpm (default 0.00043 x speed)
  power_fluctuation_std_kw: 50.0 # kW (default 0.0027 x power)
  power_fluctuation_tau_s: 15.0
  spike_prob: 0.0002             # per sample and sensor (or a mapping sensor -> probability; default 0)
  spike_size: [0.03, 0.15]       # relative, either sign
  dropout_prob: 0.0005           # per sample and sensor (NaN; or a mapping sensor -> probability; default 0)
  solids_min_flow_tph: 1.0       # solids % only above this feed + water, t/h (default (feed + water) / 3600)
