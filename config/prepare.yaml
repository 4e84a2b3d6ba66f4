# sagtwin prepare: filter a historian CSV into 30-s training and test sets.
#
# Follows section 2.2 of the paper: keep the rows where the SAG runs, the feed and the solids are
# above their operational minimum and the expert system is online; take a moving median of 6
# contiguous 5-s samples (one 30-s instant); split into contiguous segments; the largest segment is
# the training set, the next largest the test set.
#
# Every key is required (copy this file and edit it for --config). Units are in the key names.

# ---- row criteria (a window with any failing row is not a valid instant) -------------------------
feed_min_tph: 1500.0        # t/h, operational minimum of the fresh feed u1 (feed_tph >= this)
solids_min_pct: 65.0        # %, operational minimum of the feed solids u2 (solids_pct >= this)
# mill_running == 1 and expert_online == 1 are required too; a criterion whose column is absent is
# skipped (listed under skipped_criteria in summary.json). A blank flag counts as 0 (not proven on).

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
hampel:
  enabled: true
  window: 15                # instants, odd (7 on each side)
  n_sigmas: 6.0             # threshold in scaled MADs

# ---- plausible ranges of each column's median (schema units) -------------------------------------
# Used when reading: a median outside its range whose value x1000 or /1000 (x100 for a % given as
# a fraction) falls inside means the column is in the wrong unit (MW for kW, MPa for kPa, ...);
# that is an error suggesting a tag-map scale. Other out-of-range medians are warnings.
plausible_ranges:           # [low, high]
  bearing_pressure_kpa: [1000.0, 20000.0]   # kPa
  motor_power_kw: [1000.0, 40000.0]         # kW
  feed_tph: [100.0, 10000.0]                # t/h
  solids_pct: [30.0, 95.0]                  # %
  speed_rpm: [2.0, 20.0]                    # rpm
  feed_sp_tph: [100.0, 10000.0]             # t/h
  solids_sp_pct: [30.0, 95.0]               # %
  speed_sp_rpm: [2.0, 20.0]                 # rpm
  bp_limit_kpa: [1000.0, 20000.0]           # kPa
  power_limit_kw: [1000.0, 40000.0]         # kW
