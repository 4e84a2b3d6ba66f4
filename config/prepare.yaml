# sagtwin prepare: filter a historian CSV into 30-s training and test sets.
#
# Follows section 2.2 of the paper: keep the rows where the SAG runs, the feed and the solids are
# above their operational minimum and the expert system is online; take a moving median of 6
# contiguous 5-s samples (one 30-s instant); split into contiguous segments; the largest segment is
# the training set, the next largest the test set. Beyond the paper, the transients into and out of
# mill stops are dropped too, and constant columns (a fixed-speed mill) are recognised.
#
# No value here assumes a mill's scale: the thresholds follow the data (fractions of the mill's
# own operating point) unless an absolute override is set. A --config file may hold only the keys
# it changes; the others take the values of this file (groups such as hampel key by key).
# Units are in the key names (_s seconds, _tph t/h, _pct %, _kw kW; _fraction is a ratio).

# ---- when the mill runs ---------------------------------------------------------------------------
# With a mill_running column: running = (mill_running == 1). Without one, running is derived from
# the motor power: running = motor_power_kw >= running_power_fraction x the mill's "on" power level,
# the on level being the 90th percentile of the finite motor_power_kw samples (the power of a
# running mill unless the mill is stopped 90 % of the time). A stopped motor draws ~0 kW; a mill
# grinding ore draws far more than 30 % of its usual power, and the band in between (a mill being
# emptied or turning idle) is below the feed minimum anyway. summary.json: running_rule.
running_power_fraction: 0.3

# ---- row criteria (a window with any failing row is not a valid instant) ------------------------
# The operating point of the mill is the median of each CV/MV over the running rows (summary.json:
# operating_point). The minimums are fractions of it, or absolute when the *_tph / *_pct key is set
# (a number overrides the fraction; null = use the fraction). summary.json: thresholds.
feed_min_fraction: 0.5      # feed_tph >= this x the running median feed (0.5 x 2,945 = 1,472 t/h
                            # on the reference mill, whose operators' minimum is 1,500 t/h)
feed_min_tph: null          # t/h, absolute feed minimum; overrides feed_min_fraction when set
solids_min_fraction: 0.88   # solids_pct >= this x the running median solids (0.88 x 74.2 = 65.3 %)
solids_min_pct: null        # %, absolute solids minimum; overrides solids_min_fraction when set
# expert_online == 1 is required too. A criterion whose column is absent is skipped (listed under
# skipped_criteria in summary.json). A blank flag counts as 0 (not proven on).

# ---- stops and their transients ------------------------------------------------------------------
# A stop is a run of rows that are not running or below the feed minimum (a trip, a planned
# shutdown, a starved mill) lasting at least stop_min_s. The rows within the margins before the stop
# begins (the feed ramp-down and grind-out into a shutdown; what led to a trip) and after it ends
# (the restart: ramp-up and refilling to the operating load) are not nominal operation and are
# dropped as stop_transient. A mill needs roughly an hour after a restart to refill and settle at its
# operating load and bearing pressure, and planned shutdowns are prepared for by 20-30 min of
# reduced feed; shorter interruptions are ordinary disturbances of nominal operation.
stop_min_s: 600.0           # s, shorter runs of stopped / low-feed rows are not stops (0 = any run)
stop_margin_before_s: 1800.0  # s, rows this long before a stop begins are dropped (0 = none)
stop_margin_after_s: 3600.0   # s, rows this long after a stop ends are dropped (0 = none)

# ---- feed deficits (a feeder that cannot follow its setpoint) ------------------------------------
# With a feed_sp_tph column: a run of rows with feed_tph < (1 - feed_deficit_fraction) x feed_sp_tph
# lasting at least feed_deficit_min_s is a feed deficit (ore starvation, a blocked chute, a feeder at
# its limit: the expert asks for ore the plant cannot deliver). The mill then runs on less ore than
# its operating point and grinds its charge down: not nominal operation, and a model trained there,
# or a detector fed those errors, would learn or flag the event instead of the mill. The deficit's
# rows fail as feed_starved. A feed loop in control (a PI loop has no steady-state error) follows
# its setpoint within its noise except for a minute or two after a step: on the simulated mills no
# run of a 5 % deficit outside starvation lasts 150 s, while a feeder limited by the ore on hand
# runs 3-9 % short for hours. summary.json: feed_deficits. Skipped (skipped_criteria:
# feed_follows_setpoint) without feed_sp_tph.
feed_deficit_fraction: 0.05 # fraction of feed_sp_tph; null = do not check
feed_deficit_min_s: 300.0   # s, shorter deficits are a loop catching up with a setpoint step

# ---- upsets and the recovery after them ----------------------------------------------------------
# An upset is a run of running rows that fail a process criterion (solids below their minimum: a
# water valve failed open; a feed deficit; the expert offline: an operator in manual) lasting at
# least upset_min_s. The mill then recovers for a while (the charge refills after starvation, the
# slurry thickens after a dilution, the expert takes the mill back from where the operator left it):
# the rows up to upset_margin_after_s after an upset fail as upset_recovery. In 30 simulated days
# of the reference mill, the detector's longest runs of rejections on data kept by the criteria
# alone sat in the hour after a valve fault and after a starvation. summary.json: upsets.
upset_min_s: 600.0          # s, shorter failures (a few minutes in manual) are dropped row by row only
upset_margin_after_s: 3600.0  # s, rows this long after an upset are dropped (0 = none), as after a stop

# ---- constant columns ----------------------------------------------------------------------------
# A CV/MV whose running values are almost always one value (the speed of a fixed-speed mill) is
# "constant": listed under constant_columns in summary.json, never checked for stuck runs, written
# unchanged (no Hampel filter). identify and the detector drop such columns from regressors and
# tests. Constant = at least constant_min_fraction of its finite running samples lie within
# constant_tolerance_fraction x |median| of the running median.
constant_min_fraction: 0.95
constant_tolerance_fraction: 0.001   # 0.1 % of the value (a 12 rpm reading within +-0.012 rpm)

# ---- the median instants -------------------------------------------------------------------------
instant_s: 30.0             # s, window of the median, aligned to the epoch (floor(t / 30 s));
                            # data coarser than this keep their own period (reported as instant_s)
min_samples_fraction: 0.5   # each CV/MV needs at least this fraction of the expected samples of a
                            # window present (3 of 6 at 5 s), so a dropout of a sample or two is fine
max_bridged_gap_s: 60.0     # s, a data gap (missing rows, windows with too few samples) up to this
                            # long is bridged by linear interpolation; longer gaps end a segment.
                            # A failed criterion always ends a segment.

# ---- stuck sensors -------------------------------------------------------------------------------
stuck_min_s: 120.0          # s, a run of exactly repeated values lasting at least this long
stuck_min_samples: 4        # ... and at least this many samples (matters for 1-min data)
stuck_columns:              # columns checked; stuck samples become NaN (counted as "stuck")
  - bearing_pressure_kpa
  - motor_power_kw
  - feed_tph
  - solids_pct
  - speed_rpm

# ---- spikes --------------------------------------------------------------------------------------
# The 30-s median already removes spikes of up to 2 samples in 6. The Hampel filter then replaces
# 30-s instants of the CVs and MVs farther than n_sigmas scaled MADs (1.4826 x MAD) from the median
# of a centred window by that median, inside the training and test segments. With a window of 7
# the MAD is a rough scale estimate: on pure Gaussian noise about 1.4 % of instants get replaced
# (by their local median, so harmlessly); a window of 11 gives about 0.5 %, 15 about 0.2 %.
# train_raw.csv / test_raw.csv hold the instants before this filter.
hampel:
  enabled: true
  window: 15                # instants, odd (7 on each side)
  n_sigmas: 6.0             # threshold in scaled MADs

# ---- units: plausible ranges of each column's median (schema units) ------------------------------
# Checked when reading (also by `sagtwin bag from-csv`). The ranges hold for any SAG mill, from
# pilot scale to 40-ft mills; they catch a unit mistake, not a bad value. A median outside its range
# whose value in a likely wrong unit falls inside (MW, MPa, kt/h: x1000; bar, a fraction: x100;
# W, Pa, kg/h: /1000; % of critical speed for rpm) is an error suggesting a tag-map scale, and so is
# a specific energy (median power / median feed) 1000x outside its range, or a setpoint or limit
# column 100x or 1000x off its measured column. Other out-of-range medians are warnings.
plausible_ranges:           # [low, high]
  bearing_pressure_kpa: [500.0, 25000.0]    # kPa
  motor_power_kw: [10.0, 50000.0]           # kW
  feed_tph: [0.5, 15000.0]                  # t/h
  solids_pct: [30.0, 95.0]                  # %
  speed_rpm: [2.0, 45.0]                    # rpm (60-85 % of the critical 42.3/sqrt(D m) rpm)
  feed_sp_tph: [0.5, 15000.0]               # t/h
  solids_sp_pct: [30.0, 95.0]               # %
  speed_sp_rpm: [2.0, 45.0]                 # rpm
  bp_limit_kpa: [500.0, 25000.0]            # kPa
  power_limit_kw: [10.0, 50000.0]           # kW
  specific_energy_kwh_t: [1.0, 100.0]       # kWh/t, median motor_power_kw / median feed_tph

# ---- outliers: valid ranges of the values (schema units) -----------------------------------------
# null = off. A mapping {column: [low, high]} (either bound may be null) makes every value of that
# column outside [low, high] NaN before anything else (counted per column as out_of_range_values in
# summary.json); `sagtwin onboard` fills it from robust percentiles of the mill's own data.
# Example: valid_ranges: {bearing_pressure_kpa: [2000.0, 4500.0], feed_tph: [0.0, null]}
valid_ranges: null
