# The supervisory optimiser of the expert's adjustable limits y^LIM (the paper's Eq. 1; package
# sagtwin_ros/supervisor/). At every decision instant it runs the twin's closed loop (expert ->
# regulatory -> NARX) from the current state for many candidate y^LIM trajectories in one batched
# call, scores them with the objective below and advises the best one's first block. It advises
# only while the twin is trustworthy (section `trust`); otherwise it holds the operator's y^LIM.
#
# Every threshold is either relative (fractions of the operator's y^LIM, of the critical limits)
# or the mill's own with no default (`critical`): nothing here assumes the reference mill's scale.

period_s: 30              # s between decisions (a multiple of the model's 30-s instant)
horizon_steps: 20         # N_S, instants of the twin's free run per candidate (20 x 30 s = 10 min)
blocks: [4, 16]           # move blocking: y^LIM is held over each block of instants (sum = horizon_steps);
                          # a candidate is one y^LIM per block, and only the first block is applied

critical:                 # the mill's critical limits, kPa and kW: above them the mill is overloaded /
                          # the motor above its rating. No default: they are the mill's own (for the
                          # simulated plants, their plant.yaml `critical` section is used)
  bearing_pressure_kpa: null
  motor_power_kw: null

bounds:                   # the y^LIM the supervisor may advise, relative to the operator's y^LIM in force
  below_fraction: [0.02, 0.03]    # [pressure, power]: at most this fraction below the operator's
  above_fraction: [0.03, 0.06]    # at most this fraction above it, and never above the ceiling:
  headroom_quantile: 1.0          # the expert lets a CV overshoot its y^LIM: the advice stays below each
                                  # critical limit by this quantile of CV - y^LIM over the training data
                                  # (kPa, kW; 1 = the largest overshoot seen; 0 = no headroom)
  within_envelope: [true, false]  # [pressure, power] (or one bool for both): and within the training data's
                                  # p99.5 of the CV, so the twin is not asked about limits the mill never
                                  # ran at: the pressure, whose overload point moves with the liner wear the
                                  # twin does not see; not the power, whose critical limit is the drive's
                                  # fixed rating (supervisor/ceiling.py)
max_move_fraction: [0.004, 0.008] # the largest y^LIM move per decision (and between blocks), fraction
                                  # of the operator's y^LIM, [pressure, power]

objective:                # maximised: predicted tonnes over the horizon minus the penalties below, all
                          # in tonnes (scaled by the tonnes of one instant at the predicted feed)
  grind_weight: 0.5       # in [0, 1]: the throughput term is (1 - w) x the predicted feed + w x the
                          # tonnes the predicted motor energy grinds at the training data's specific
                          # energy (kWh/t). The load's time constant is hours: a 10-min horizon sees the
                          # feed a y^LIM move brings only in part, the grinding power it buys at once
  critical_weight: 20.0   # per % that a CV's interval upper bound exceeds its critical limit, per instant
  margin_fraction: 0.002  # the penalty starts this fraction of the critical limit below it (0 = at it)
  constraint_steps: 4     # the upper bounds are kept below critical over the first this many steps (<=
                          # horizon_steps): the decision is made again every period_s, so the far steps'
                          # wide intervals need not hold back the move of the first block
  move_weight: 0.05       # per % of y^LIM moved (first block against the limits in force, and between blocks)

search:
  method: cem             # "cem": cross-entropy (iterations x candidates/iterations samples, refined
                          # around the elite); "grid": a regular grid over the feasible box
  candidates: 512         # twin free runs per decision (the hold, the operator's y^LIM, is always one)
  iterations: 4           # cross-entropy iterations (the candidates are split evenly)
  elite_fraction: 0.1     # share of each iteration's best samples that define the next one
  seed: 0                 # the search's random generator (a decision is reproducible)

intervals:                # prediction intervals of the forecast, per horizon step and CV (split conformal)
  level: 0.99             # two-sided coverage: the error quantiles (1 - level) / 2 and (1 + level) / 2

trust:                    # when any rule fires the supervisor holds the operator's y^LIM and says why
  max_m_fraction: 0.5     # the detector's counter M above this fraction of M_D (either CV)
  hold_after_swap_s: 1800 # s after a mill-model swap (a new model has not proven itself yet)
  max_input_age_s: 90     # s: the newest instant older than this (stale input) -> hold
  min_valid_instants: 20  # valid instants in a row needed after a stop, an outage or a bad input
  envelope_margin: 1.0    # the measured CVs and MVs outside the training data's p0.5..p99.5 widened by
                          # this many robust spreads (1.4826 MAD) -> hold (as `sagtwin evaluate` flags them)
  hand_back: ramp         # how a hold gives the operator's y^LIM back: "at_once" (in force from the next
                          # sample) or "ramp" (while holding, a limit rises towards the operator's by at most
                          # max_move_fraction per instant, whether the advice left it below theirs or they
                          # raised theirs; it comes down to theirs at once: never above the operator's)
