# Rule base of the SAG mill's fuzzy expert control system (paper section 2.1.1): the reference
# mill's. One engine (sagtwin_ros/expert.py) runs this file for the simulated real expert and for
# the digital twin's expert model. Units: kPa, kW, t/h, %, rpm; slopes per minute; setpoint changes
# per expert cycle. For another mill: write your plant's own rule base in this format, or scale and
# fit this one to your data (python -m sagtwin_ros.expert_fit fit; README: the expert model).
#
# Every cycle: inputs (margins to y^LIM, slopes, MVs) -> memberships -> the operating state ->
# its rules -> setpoint changes -> step limit -> setpoint bounds.
#
# Membership functions are triangles [a, b, c] (mu = 1 at b); -.inf / .inf make a shoulder, a = b
# (or b = c) a vertical edge. A state's `when` is an AND (min) of terms; a list of labels is an OR
# (max); "not X" is 1 - mu. The state with the maximum membership is the operating state; ties go
# to the lower rank (more critical). Inside the state, the rules encode the hierarchy of actions:
# each rule's `if` says which MVs earlier in the hierarchy have no room left. Consequents are
# first-order Sugeno: a number is a constant change, {const: c0, <input>: c1, ...} is
# c0 + c1 * input; a setpoint a rule does not name is not changed by it, `then: {}` holds. The
# output is the average of the selected state's rules weighted by their firing strength (a rule
# firing without an action on a setpoint dilutes the others' change of it).

cycle_s: 30            # s between expert cycles (the 30-s instants of the twin)
slope_instants: 8      # least-squares slopes over the last 9 instants (4 min)
min_activation: 0.05   # below this no state is active: setpoints hold

default_limits:        # y^LIM, the adjustable upper limits (the supervisory degrees of freedom)
  bearing_pressure_kpa: 6300.0
  motor_power_kw: 20000.0

setpoint_limits:       # bounds of the setpoints the expert may write, and the largest step per cycle
                       # (min = max pins a setpoint, e.g. the speed of a fixed-speed mill)
  feed_sp_tph:   {min: 1800.0, max: 3400.0, max_step: 80.0}
  solids_sp_pct: {min: 71.0,   max: 78.0,   max_step: 0.5}
  speed_sp_rpm:  {min: 8.9,    max: 9.95,   max_step: 0.1}

reference_scales:      # the operating point this rule base was written for (not used by the engine):
                       # level = median, spread = IQR / 1.349, of the 30-s instants with the mill running
                       # under the expert (the reference mill: 180 simulated days, 485,274 prepared
                       # instants). sagtwin_ros.expert_fit scales the rule base from these to another
                       # mill's measured scales (README: the expert model).
  bearing_pressure_kpa: {level: 6138.0,  spread: 113.5}
  motor_power_kw:       {level: 19243.0, spread: 633.3}
  feed_tph:             {level: 2956.0,  spread: 340.7}
  solids_pct:           {level: 74.15,   spread: 0.849}
  speed_rpm:            {level: 9.278,   spread: 0.1842}

inputs:
  bp_margin:           # y^LIM_1 - bearing pressure, kPa (negative: above the limit)
    over:   [-.inf, -100.0, 50.0]
    high:   [-50.0, 100.0, 250.0]
    normal: [150.0, 350.0, 600.0]
    low:    [450.0, 700.0, .inf]
  bp_slope:            # kPa/min
    falling: [-.inf, -6.0, 0.0]
    steady:  [-6.0, 0.0, 6.0]
    rising:  [0.0, 6.0, .inf]
  pw_margin:           # y^LIM_2 - motor power, kW
    over:   [-.inf, -200.0, 100.0]
    high:   [-100.0, 300.0, 800.0]
    normal: [500.0, 1200.0, 2000.0]
    low:    [1500.0, 2500.0, .inf]
  pw_slope:            # kW/min
    falling: [-.inf, -80.0, 0.0]
    steady:  [-80.0, 0.0, 80.0]
    rising:  [0.0, 80.0, .inf]
  speed:               # rpm
    at_min:  [-.inf, 8.9, 9.0]
    raised:  [9.3, 9.6, .inf]
    at_max:  [9.8, 9.95, .inf]
  solids:              # %
    at_min:  [-.inf, 71.0, 71.6]
    lowered: [-.inf, 73.0, 75.0]
    at_max:  [77.4, 78.0, .inf]
  feed_lag:            # feed setpoint - feed, t/h
    following: [-.inf, 40.0, 150.0]
    lagging:   [40.0, 150.0, .inf]

states:
  - name: critical_pressure        # above the pressure limit: tonnage is cut at once, speed helps
    rank: 1
    when: {bp_margin: over}
    rules:
      - name: speed_up_and_cut_feed
        if: {speed: not at_max}
        then: {speed_sp_rpm: 0.08, feed_sp_tph: {const: -40.0, bp_margin: 0.2}}
      - name: cut_feed_and_dilute
        if: {speed: at_max}
        then: {feed_sp_tph: {const: -60.0, bp_margin: 0.3}, solids_sp_pct: -0.3}

  - name: critical_power           # above the power limit: slow down, then cut tonnage
    rank: 2
    when: {pw_margin: over}
    rules:
      - name: slow_down
        if: {speed: not at_min}
        then: {speed_sp_rpm: {const: -0.06, pw_margin: 0.0001}}
      - name: cut_feed
        if: {speed: at_min}
        then: {feed_sp_tph: -50.0}

  - name: overload                 # pressure high and rising while power falls: past the power peak
    rank: 3
    when: {bp_margin: [high, over], bp_slope: rising, pw_slope: falling}
    rules:
      - name: cut_feed_and_dilute
        then: {feed_sp_tph: -60.0, solids_sp_pct: -0.3}

  - name: high_rising_pressure     # the hierarchy: speed first, then solids, then tonnage
    rank: 4
    when: {bp_margin: high, bp_slope: rising}
    rules:
      - name: speed_up
        if: {speed: not at_max}
        then: {speed_sp_rpm: 0.06}
      - name: dilute
        if: {speed: at_max, solids: not at_min}
        then: {solids_sp_pct: -0.3}
      - name: cut_feed
        if: {speed: at_max, solids: at_min}
        then: {feed_sp_tph: -40.0}

  - name: high_power               # power near its limit and not falling: ease the speed
    rank: 5
    when: {pw_margin: high, pw_slope: [steady, rising]}
    rules:
      - name: ease_speed
        if: {speed: not at_min}
        then: {speed_sp_rpm: -0.03}
      - name: ease_feed
        if: {speed: at_min}
        then: {feed_sp_tph: -20.0}

  - name: high_pressure            # near the limit but steady or falling: hold
    rank: 6
    when: {bp_margin: high, bp_slope: [steady, falling]}
    rules:
      - name: hold
        then: {}

  - name: low_load                 # far below the pressure limit: push tonnage, restore speed
    rank: 7
    when: {bp_margin: low}
    rules:
      - name: push_feed
        if: {feed_lag: following, pw_margin: not high}
        then: {feed_sp_tph: 60.0}
      - name: restore_speed
        if: {speed: raised}
        then: {speed_sp_rpm: -0.05}
      - name: restore_solids
        if: {solids: lowered}
        then: {solids_sp_pct: 0.2}

  - name: normal                   # in the band: push tonnage gently, restore speed and solids
    rank: 8
    when: {bp_margin: normal}
    rules:
      - name: push_feed
        if: {feed_lag: following, bp_slope: not rising, pw_margin: not high}
        then: {feed_sp_tph: 25.0}
      - name: restore_speed
        if: {speed: raised, bp_slope: [steady, falling]}
        then: {speed_sp_rpm: -0.03}
      - name: restore_solids
        if: {solids: lowered, bp_slope: [steady, falling]}
        then: {solids_sp_pct: 0.1}
