# The digital twin: identification (sagtwin identify) and forecasting (sagtwin evaluate, nodes).
# Units: an "instant" is one row of the prepared data, i.e. one period of its instant grid
# (prepare.yaml: instant_s, 30 s by default); the twin takes the period from the data itself.

steps: 5                 # forecast horizon N, instants (at 30-s instants: 5 x 30 s = 2.5 min)
n_e: 120                 # Eq. 6: instants used to re-estimate the regulatory state and bias (1 h at 30 s)
workers: null            # processes for the order grids (null: min(2, CPU count)); results do not depend on it

regulatory:
  orders: [1, 2, 3, 4, 5, 6, 7, 8]   # model orders tried (Eq. 4), states
  alpha: 0.05                        # significance of "fits better than the smaller order"

narx:
  lags: [2, 4, 6, 8, 12, 16]         # m = n previous instants tried (Eq. 3/5)
  neurons: [1, 2, 4, 8]              # hidden neurons tried (one hidden layer, tanh)
  restarts: 3                        # random restarts of the chosen order (best kept)
  alpha: 0.05                        # significance of "fits better than the smaller combination"
  seed: 0                            # seed of the restarts' initial weights
  # What the mill model (the NARX and its ARX peer, on the same data) is fitted on:
  data: pool                         # pool: every nominal segment but the test set (dataset/pool.csv); train: train.csv only (the paper)
  max_instants: 25000                # at most this many instants: each segment gives at most a common share, from its middle
  validation: segments               # segments: every 5th segment held out whole (~20 %, other operating points; one segment: its tail); blocks: 20 % in 4 blocks over the data; tail: the last 20 %
