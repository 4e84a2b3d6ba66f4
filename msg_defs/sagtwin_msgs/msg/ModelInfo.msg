# Description of the model currently in service.
std_msgs/Header header

uint32 version      # model version, increases with every retraining
string model_dir    # directory holding the model files
string data_hash    # hash of the training data set
uint32 lags         # number of input lags of the NARX model
uint32 neurons      # number of hidden neurons
string trained_at   # training time, ISO 8601 UTC
string reason       # why the model was (re)trained
