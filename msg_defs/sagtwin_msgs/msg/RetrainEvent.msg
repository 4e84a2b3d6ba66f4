# Outcome of one retrain job of the mill model (NARX) in narx_plant.
# header.stamp = the instant from which the outcome applies (the model swap instant).
std_msgs/Header header

uint32 job_id                 # id returned by the Retrain service
string cv                     # CV whose detector asked for it ("" = all / manual)
string reason                 # why it was requested (tests rejected, M)
builtin_interfaces/Time data_end   # last instant of the training window
uint32 instants               # instants in the training window N_E
bool accepted                 # the candidate replaced the live model
string message                # the gate's verdict, with numbers
float64[] live_rmse_pct       # held-out one-step RMSE of the live model per CV, percent
float64[] candidate_rmse_pct  # held-out one-step RMSE of the candidate per CV, percent
float64 train_s               # wall time of the training, s
uint32 model_version          # version in service after this event
