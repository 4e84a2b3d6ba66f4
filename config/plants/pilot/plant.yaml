# The pilot plant: a small SAG mill at the original scale of le Roux et al. (2013): 59.12 m3,
# P_max 1,662 kW x speed, the survey's 65.2 t/h, fixed speed at 71.2 % of critical. No expert
# system: a PI load loop on the bearing pressure writes the feed setpoint; the solids PI holds a
# fixed solids setpoint; the speed is the drive's constant speed. Its historian logs only the
# time, the two CVs and the three MVs, in its own units (export.yaml). Units in the comments
# (schema units: kPa, kW, t/h, %, rpm); times in seconds unless named _h/_days/_min.
#
# Nominal point (an exact steady state of the calibrated mill, see `nominal`):
#   motor power 1,183 kW (le Roux's survey), bearing pressure 3,500 kPa = 35.0 bar (at half liner
#   wear), feed 65.2 t/h, solids 75 %, speed 15.06 rpm (71.2 % of the critical 21.15 rpm of a
#   4.0 m mill), filling J_T 0.329 (le Roux's survey: 0.337 with its circuit's recycle).
#
# Every absolute number below is this mill's own (a pilot is ~1/15 of the reference's power
# and 1/40 of its tonnage); keys left out would follow the nominal point
# (sagtwin_ros/plant/defaults.py).

# Tuning (SIMC): a feed step of +5 % raises the pressure by ~30 kPa with a time constant of ~30 min
# (then a slow drift, ~1 kPa/h, as the ball charge follows), i.e. K ~ 9.5 kPa/(t/h), tau ~ 1800 s,
# delay ~ 90 s (conveyor, feeder, PV filter); a closed-loop time constant of 15 min gives
# kc = tau / (K (15 min + delay)) ~ 0.19 (t/h)/kPa and ti = tau = 1800 s.
controller:                      # PI load loop: bearing pressure -> feed setpoint, every 5 s
  kind: pi_load
  setpoint_kpa: 3500.0           # kPa (35.0 bar; default: the nominal pressure)
  kc: 0.19                       # (t/h) per kPa of error (e = setpoint - filtered pressure)
  ti_s: 1800.0                   # s
  pv_filter_s: 30.0              # s, PV filter of the measured pressure
  pv_median_samples: 3           # spike rejection: median of the last 3 readings
  out_min: 40.0                  # t/h, feed setpoint range of the loop
  out_max: 85.0                  # t/h
  rate_max: 0.05                 # (t/h)/s on the feed setpoint
  cycle_s: 30                    # s, the operators' instants (30-s medians) while in manual

sample_s: 5                      # historian and DCS sampling period, s
start_time: "2026-01-01T00:00:00Z"
warmup_h: 6                      # simulated before the first recorded sample (discarded), h

# Mechanistic mill: le Roux et al. (2013) parameters (reference sheet), pilot scale.
mill:
  diameter_m: 4.0                # inside liners; critical speed 42.3/sqrt(D) = 21.15 rpm
  v_mill: 59.12                  # m3 (le Roux)
  liner_volume_gain: 0.03        # fraction of volume gained at full liner wear
  alpha_f: 0.055                 # fines fraction of the feed (le Roux)
  alpha_r: 0.465                 # rock fraction of the feed (le Roux, nominal)
  eps_sv: 0.6                    # (le Roux)
  alpha_p: 1.0                   # (le Roux)
  alpha_phif: 0.01               # (le Roux)
  d_pv: 1.5                      # power loss with filling (le Roux 0.5; steeper: the power follows the load)
  d_ps: 0.5                      # power loss with rheology (le Roux)
  chi_p: 0.0
  v_pmax_nominal: 0.36           # filling at maximum power (le Roux 0.34: operated below the peak)
  v_pmax_speed_slope: 0.0        # fixed speed
  phi_pmax: 0.57                 # (le Roux)
  d_s: 3.2                       # t/m3
  d_b: 7.85                      # t/m3
  liner_breakage_loss: 0.2       # phi_r rises 20 % at full liner wear
  m_shell_t: 70.0                # t, shell of a 4.0 x 4.7 m mill
  m_liner_new_t: 40.0            # t, new liners
  liner_mass_loss: 0.35          # fraction of liner mass worn away at the end of life
  brg_offset_kpa: 0.0
  min_rotating_rpm: 1.0          # below it the charge does not tumble

# Nominal point: an exact steady state after calibration of V_V, P_max, phi_r, phi_f, phi_b
# (the holdups are le Roux's survey; solids from the open-circuit water balance).
nominal:
  feed_tph: 65.2                 # t/h (le Roux's survey)
  solids_pct: 75.0               # % by mass (water 21.7 m3/h)
  speed_rpm: 15.06               # rpm, 71.2 % of critical (le Roux's alpha_speed 0.712)
  power_kw: 1183.0               # kW (le Roux's survey)
  bearing_pressure_kpa: 3500.0   # kPa (35.0 bar)
  ball_feed_tph: 5.69            # t/h (le Roux's survey)
  x_mw: 4.85                     # m3 (le Roux)
  x_mr: 1.82                     # m3 (le Roux)
  x_mb: 8.51                     # m3 (le Roux)
  fines_fraction: 0.22           # le Roux's X_mf / X_ms = 1.09 / 4.90
  liner_wear: 0.5

# The plant's physical critical limits (sagtwin_ros/plant/critical.py), apart from the expert's
# adjustable limits y^LIM (its tuning, in `limits` below). Set from the mill's physics and equipment,
# never from a supervisor's results. Critical time is the share of running time above either.
critical:
  # overload: the pressure at the power peak (filling J_T = v_Pmax), 3,608 kPa at the nominal speed
  # and the calibration liner wear (new liners 3,715, fully worn 3,500: the liner mass moves it)
  bearing_pressure_kpa: 3610
  motor_power_kw: 1340           # drive rating, kW (the nominal 1,183 kW is 88 % of it; the fixed-speed mill's power peak is 1,197 kW, so it never reaches it)

# DCS regulatory layer (velocity-form PI, output saturation and rate limit).
dcs:
  feed:                          # feeder -> conveyor (transport delay) -> belt scale -> mill
    kc: 0.35                     # (t/h command) / (t/h error)
    ti_s: 60.0
    out_min: 0.0                 # t/h
    out_max: 90.0                # t/h, feeder capacity
    rate_max: 0.25               # (t/h)/s
    feeder_lag_s: 10.0
    transport_delay_s: 40.0      # conveyor
  water:                         # mill-inlet water valve, reverse acting on solids %
    kc: -0.36                    # (m3/h) / %
    ti_s: 20.0
    out_min: 2.0                 # m3/h
    out_max: 45.0                # m3/h
    rate_max: 0.2                # (m3/h)/s
    valve_lag_s: 8.0
  speed:                         # fixed-speed drive: the nominal speed whenever the mill runs
    fixed: true
    coast_s: 15.0                # time constant of a coasting stop

# Ore and liner disturbances (the same ore families as the reference; a shorter liner life).
ore:
  regime_mean_h: 30.0
  blend_h: 1.0
  hardness_levels: [0.95, 1.05, 1.12, 1.20]
  hardness_weights: [0.25, 0.40, 0.25, 0.10]
  hardness_walk_std: 0.03
  hardness_walk_tau_h: 3.0
  rock_fraction_levels: [0.40, 0.465, 0.53]
  rock_fraction_weights: [0.3, 0.4, 0.3]
  rock_fraction_walk_std: 0.02
  rock_fraction_walk_tau_h: 1.0
liner:
  life_days: 90.0
  initial_wear: 0.3
  change_h: 24.0

# Events (Poisson arrivals; durations lognormal with the given median and 90th percentile).
events:
  trip:           {per_day: 0.3,  median_min: 45,  p90_min: 240}   # unplanned mill stop
  planned_stop:   {per_day: 0.2,  median_min: 240, p90_min: 720}   # maintenance stops
  manual:         {per_day: 0.2,  median_min: 60,  p90_min: 240}   # load loop in manual
  starvation:     {per_day: 0.3,  median_min: 45,  p90_min: 150}   # ore availability drops
  valve_fault:    {per_day: 0.1,  median_min: 20,  p90_min: 60}    # water valve fails open
  comm_outage:    {per_day: 0.3,  median_min: 10,  p90_min: 60}    # historian rows missing
  stuck_sensor:   {per_day: 0.15, median_min: 10,  p90_min: 40,    # one sensor frozen
                   sensors: [bearing_pressure_kpa, motor_power_kw, feed_tph, water_m3h]}
  restart_manual_min: 45         # after every stop the operator ramps the feed up in manual
  ramp_down_min: 40              # before a planned stop (and a liner change) the feed ramps down
  starvation_tph: [25.0, 55.0]   # available ore during starvation, t/h (uniform)
  operator_feed_sp_tph: 60.0     # where the operator's restart ramp ends, t/h

# The operator while the load loop is in manual, at restarts and before planned stops.
operator:
  period_min: 5                  # min between moves
  cut_tph: 3.5                   # feed setpoint cut when the pressure is above its alarm, t/h
  raise_tph: 2.5                 # raise when the pressure is well below the alarm, t/h
  raise_below_kpa: 250.0         # "well below": this far under the alarm, kPa
  follow_tph: 2.5                # raise only while the feed is within this of its setpoint, t/h
  feed_sp_range_tph: [40.0, 80.0]
  restart_feed_tph: 25.0         # first feed setpoint after a stop, t/h
  restart_ramp_tph_per_min: 1.2  # (t/h)/min
  restart_solids_pct: 75.0       # %
  ramp_down_to_tph: 25.0         # feed setpoint reached at a planned stop, t/h

# No expert, so no y^LIM: the operators' high-pressure alarm (and a power alarm), fixed.
limits:
  change_per_day: 0.0
  bearing_pressure_kpa: [3650.0]
  motor_power_kw: [1300.0]

# Sensors: white noise (std), the power fluctuation of the tumbling charge (AR(1)), spikes
# (outliers), dropouts (NaN). The speed is the drive's constant speed: no noise, no spikes.
sensors:
  noise_std:
    bearing_pressure_kpa: 4.0    # kPa (0.04 bar)
    motor_power_kw: 3.0          # kW
    feed_tph: 0.5                # t/h (belt scale)
    water_m3h: 0.1               # m3/h (flow meter; solids % is computed from feed and water)
    speed_rpm: 0.0               # rpm: a constant reading
  power_fluctuation_std_kw: 4.0  # kW
  power_fluctuation_tau_s: 10.0
  spike_prob:                    # per sample (outliers)
    {bearing_pressure_kpa: 0.0005, motor_power_kw: 0.0005, feed_tph: 0.0005, water_m3h: 0.0005, speed_rpm: 0.0}
  spike_size: [0.03, 0.2]        # relative, either sign
  dropout_prob:                  # per sample (NaN)
    {bearing_pressure_kpa: 0.002, motor_power_kw: 0.002, feed_tph: 0.002, water_m3h: 0.002, speed_rpm: 0.0}
  solids_min_flow_tph: 1.0       # solids % only above this feed + water, t/h
