# ROS parameters of the graph's nodes (sagtwin launch / ros2 launch pass this file to every node).
# Keys that the launch file sets from its arguments (mode, model_dir, dataset, hours, rate, scenario,
# source, onset_fraction, output_dir) are NOT repeated in the node sections below: rclpy lets a
# node-specific section of a params file win over a `-p name:=value` given for all nodes, so a
# value here would silently beat the launch argument.
# Units: s for times, instants are 30-s steps, limits in [kPa, kW].
/**:
  ros__parameters:
    # samples of process/sample the source keeps for a late joiner (TRANSIENT_LOCAL), and that a
    # respawned node asks for: enough for narx_plant's history and retrain windows (5 h of 5-s samples)
    sample_history: 3600
    # a stamp more than stamp_jump_periods periods of the input (sample periods; instants for the
    # detector's prediction errors) after the last one is held until stamp_confirm later ones
    # continue it: a real gap costs that many samples of delay, a bogus far-future stamp is dropped
    stamp_jump_periods: 20.0
    stamp_confirm: 3

/**/process:
  ros__parameters:
    max_in_flight: 20        # instants published ahead of the last prediction error (rate 0)
    settle_s: 1.0
    drain_timeout_s: 30.0
    peer_timeout_s: 30.0     # narx_plant silent this long -> stop waiting for its acknowledgements

/**/narx_plant:
  ros__parameters:
    swap_delay: 4            # instants from a detection to the model swap (training runs meanwhile)
    detector_sync: true      # handle an instant only after the detector reported on the previous one
    detector_sync_timeout_s: 30.0  # a respawning detector takes ~10 s; then go on without it
    stale_timeout_s: 120.0   # no sample for this long (wall) -> STALE diagnostic
    sample_period_s: 0.0     # 0 = learn the source's period from consecutive stamps

/**/detector:
  ros__parameters:
    request_timeout_s: 10.0
    outcome_timeout_s: 60.0  # a job's outcome not there this long after its swap instant -> dropped

/**/expert:
  ros__parameters:
    settle_s: 1.0

/**/recorder:
  ros__parameters:
    chunk_interval_s: 5.0    # a chunk is written at least this often, s (what a crash can lose)
    queue_depth: 4000        # >= sample_history: a respawned recorder gets all the publishers keep
