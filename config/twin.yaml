# The digital twin: identification (sagtwin identify) and forecasting (sagtwin evaluate, nodes).
# Units: instants are 30-s steps of the prepared data.

steps: 5                 # forecast horizon N, instants (5 x 30 s = 2.5 min)
n_e: 120                 # Eq. 6: instants used to re-estimate the regulatory state and bias (1 h)

regulatory:
  orders: [1, 2, 3, 4, 5, 6, 7, 8]   # model orders tried (Eq. 4)
  alpha: 0.05                        # significance of "fits better than the smaller order"

narx:
  lags: [2, 4, 6, 8, 12, 16]         # m = n previous instants tried (Eq. 3/5)
  neurons: [1, 2, 4, 8]              # hidden neurons tried (one hidden layer, tanh)
  restarts: 3                        # random restarts of the chosen order (best kept)
  alpha: 0.05                        # significance of "fits better than the smaller combination"
  seed: 0
