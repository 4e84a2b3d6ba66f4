# A fleet: several mills in one DDS graph (sagtwin launch --fleet config/fleet.yaml).
# Each mill runs the launch file's graph under its own namespace, with its own detector,
# retraining and bag (<bag_dir>/<namespace>/); the mills' nodes are shared over `processes` OS
# processes (each composes its mills' nodes on one executor). Keys of a mill (and of `defaults`)
# are the launch arguments of `sagtwin launch` (see `sagtwin launch --help`); paths are relative
# to this file. Numbers that are doubles (hours, rate) are written with a decimal point.
processes: 2        # OS processes the mills are shared over (default: the CPU count)
executor: events    # events (rclpy's C++ EventsExecutor: a wake-up's cost does not grow with the
                    # mills of the process) or multi_threaded (rclpy's Python executor on `threads`)
threads: 8          # multi_threaded: executor threads per process
defaults:
  model_dir: ../runs/default/model
  dataset: ../runs/default/dataset
  bag_dir: ../bags/fleet
  hours: 6.0
  rate: 0.0         # 0 = as fast as the graph takes it; 1.0 = real time
mills:
  - namespace: sag1             # the data set's measurements
    source: dataset
  - namespace: "sim{i:02d}"     # 3 simulated mills, seeds 21, 22, 23
    replicas: 3
    source: simulation
    seed: 21
