# Rule base of the large plant's fuzzy expert control system (config/plants/large).
#
# The same engine (sagtwin_ros/expert.py) and the same structure as config/expert.yaml (states,
# ranks, action hierarchies), retuned by this plant's control engineers for its 42-ft mill:
# nominal 5,400 kPa / 24,800 kW / 4,000 t/h / 72 % / 9.0 rpm, y^LIM around 5,650 kPa and
# 26,500 kW. Units: kPa, kW, t/h, %, rpm; slopes per minute; setpoint changes per expert cycle.
#
# Membership functions are triangles [a, b, c] (mu = 1 at b); -.inf / .inf make a shoulder.
# A state's `when` is an AND (min) of terms; a list of labels is an OR (max); "not X" is 1 - mu.
# The state with the maximum membership is the operating state; ties go to the lower rank
# (more critical). Inside the state, the rules encode the hierarchy of actions: each rule's
# `if` says which MVs earlier in the hierarchy have no room left. Consequents are first-order
# Sugeno: {const: c0, <input>: c1, ...} -> delta = c0 + c1 * input; the output is the
# weighted average of the state's rules, by firing strength.

cycle_s: 30            # s between expert cycles
slope_instants: 8      # least-squares slopes over the last 9 instants (4 min)
min_activation: 0.05   # below this no state is active: setpoints hold

default_limits:        # y^LIM, the adjustable upper limits
  bearing_pressure_kpa: 5650.0
  motor_power_kw: 26500.0

setpoint_limits:       # bounds of the setpoints the expert may write, and the largest step per cycle
  feed_sp_tph:   {min: 2800.0, max: 4800.0, max_step: 110.0}
  solids_sp_pct: {min: 68.0,   max: 75.0,   max_step: 0.4}
  speed_sp_rpm:  {min: 8.4,    max: 9.6,    max_step: 0.08}

inputs:
  bp_margin:           # y^LIM_1 - bearing pressure, kPa (negative: above the limit)
    over:   [-.inf, -80.0, 40.0]
    high:   [-40.0, 90.0, 220.0]
    normal: [130.0, 300.0, 520.0]
    low:    [400.0, 620.0, .inf]
  bp_slope:            # kPa/min
    falling: [-.inf, -5.0, 0.0]
    steady:  [-5.0, 0.0, 5.0]
    rising:  [0.0, 5.0, .inf]
  pw_margin:           # y^LIM_2 - motor power, kW
    over:   [-.inf, -270.0, 130.0]
    high:   [-130.0, 400.0, 1070.0]
    normal: [670.0, 1600.0, 2700.0]
    low:    [2000.0, 3350.0, .inf]
  pw_slope:            # kW/min
    falling: [-.inf, -110.0, 0.0]
    steady:  [-110.0, 0.0, 110.0]
    rising:  [0.0, 110.0, .inf]
  speed:               # rpm
    at_min:  [-.inf, 8.4, 8.5]
    raised:  [9.0, 9.3, .inf]
    at_max:  [9.45, 9.6, .inf]
  solids:              # %
    at_min:  [-.inf, 68.0, 68.6]
    lowered: [-.inf, 70.0, 72.0]
    at_max:  [74.4, 75.0, .inf]
  feed_lag:            # feed setpoint - feed, t/h
    following: [-.inf, 60.0, 220.0]
    lagging:   [60.0, 220.0, .inf]

states:
  - name: critical_pressure        # above the pressure limit: tonnage is cut at once, speed helps
    rank: 1
    when: {bp_margin: over}
    rules:
      - name: speed_up_and_cut_feed
        if: {speed: not at_max}
        then: {speed_sp_rpm: 0.07, feed_sp_tph: {const: -60.0, bp_margin: 0.3}}
      - name: cut_feed_and_dilute
        if: {speed: at_max}
        then: {feed_sp_tph: {const: -90.0, bp_margin: 0.45}, solids_sp_pct: -0.25}

  - name: critical_power           # above the power limit: slow down, then cut tonnage
    rank: 2
    when: {pw_margin: over}
    rules:
      - name: slow_down
        if: {speed: not at_min}
        then: {speed_sp_rpm: {const: -0.05, pw_margin: 0.00008}}
      - name: cut_feed
        if: {speed: at_min}
        then: {feed_sp_tph: -75.0}

  - name: overload                 # pressure high and rising while power falls: past the power peak
    rank: 3
    when: {bp_margin: [high, over], bp_slope: rising, pw_slope: falling}
    rules:
      - name: cut_feed_and_dilute
        then: {feed_sp_tph: -90.0, solids_sp_pct: -0.25}

  - name: high_rising_pressure     # the hierarchy: speed first, then solids, then tonnage
    rank: 4
    when: {bp_margin: high, bp_slope: rising}
    rules:
      - name: speed_up
        if: {speed: not at_max}
        then: {speed_sp_rpm: 0.05}
      - name: dilute
        if: {speed: at_max, solids: not at_min}
        then: {solids_sp_pct: -0.25}
      - name: cut_feed
        if: {speed: at_max, solids: at_min}
        then: {feed_sp_tph: -60.0}

  - name: high_power               # power near its limit and not falling: ease the speed
    rank: 5
    when: {pw_margin: high, pw_slope: [steady, rising]}
    rules:
      - name: ease_speed
        if: {speed: not at_min}
        then: {speed_sp_rpm: -0.025}
      - name: ease_feed
        if: {speed: at_min}
        then: {feed_sp_tph: -30.0}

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
        then: {feed_sp_tph: 90.0}
      - name: restore_speed
        if: {speed: raised}
        then: {speed_sp_rpm: -0.04}
      - name: restore_solids
        if: {solids: lowered}
        then: {solids_sp_pct: 0.15}

  - name: normal                   # in the band: push tonnage gently, restore speed and solids
    rank: 8
    when: {bp_margin: normal}
    rules:
      - name: push_feed
        if: {feed_lag: following, bp_slope: not rising, pw_margin: not high}
        then: {feed_sp_tph: 35.0}
      - name: restore_speed
        if: {speed: raised, bp_slope: [steady, falling]}
        then: {speed_sp_rpm: -0.025}
      - name: restore_solids
        if: {solids: lowered, bp_slope: [steady, falling]}
        then: {solids_sp_pct: 0.1}
