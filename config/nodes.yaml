# ROS parameters of the graph's nodes (sagtwin launch / ros2 launch pass this file to every node;
# launch arguments such as mode, model_dir and hours override the values here).
# Units: s for times, instants are 30-s steps, limits in [kPa, kW].
/**:
  ros__parameters:
    model_dir: runs/default/model
    dataset: runs/default/dataset

/**/process:
  ros__parameters:
    source: dataset          # dataset (prepared test set + scenario) or simulation (raw 5-s samples)
    scenario: nominal
    onset_fraction: 0.25     # scenario onset, fraction of the published span
    hours: 24.0              # plant time published, h (0 = the whole test set)
    rate: 0.0                # x real time; 0 = as fast as the graph takes it (flow controlled)
    max_in_flight: 20        # instants published ahead of the last prediction error (rate 0)
    settle_s: 1.0
    drain_timeout_s: 30.0

/**/narx_plant:
  ros__parameters:
    swap_delay: 4            # instants from a detection to the model swap (training runs meanwhile)
    detector_sync: true      # handle an instant only after the detector reported on the previous one
    detector_sync_timeout_s: 10.0
    stale_timeout_s: 120.0   # no sample for this long (wall) -> STALE diagnostic
    sample_period_s: 0.0     # 0 = learn the source's period from consecutive stamps

/**/detector:
  ros__parameters:
    request_timeout_s: 10.0

/**/expert:
  ros__parameters:
    settle_s: 1.0

/**/recorder:
  ros__parameters:
    output_dir: bags
