# A multi-step forecast made at instant k (header.stamp = time of instant k).
# Trajectories hold steps + 1 entries, i = 0..N (i = 0 is instant k itself).
std_msgs/Header header

float64 step_s              # time between consecutive trajectory steps, s
uint32 steps                # forecast horizon N, in steps
ControlledVariables[] cv    # predicted CVs, i = 0..N
ManipulatedVariables[] mv   # MVs used for the prediction, i = 0..N
Setpoints[] sp              # setpoints used for the prediction, i = 0..N
Limits limits               # limits in force at instant k
uint32 model_version        # version of the model that made the forecast
string mode                 # "closed_loop" (expert -> regulatory -> mill model, Eq. 1) or
                            # "plant_only_hold_mv" (a mill without setpoints: the mill model with
                            # the MVs held at their last measured values)
string validity             # "" = the instant is within the model's validity; else why not (the
                            # forecast is still made, flagged): "feed_deficit" (the feeder cannot
                            # follow its setpoint: ore starvation, a blocked chute) or
                            # "upset_recovery" (the hour after an upset); see validity_note
string validity_note        # one line for people ("" when valid)
ControlledVariables[] cv_lower  # the prediction interval of each step, i = 0..N (i = 0: the measured
ControlledVariables[] cv_upper  # instant itself); empty when the model stores no intervals (a model
                                # not calibrated, or a plant-only one): see interval_level
float64 interval_level          # two-sided coverage of [cv_lower, cv_upper] (0.99: about 99 % of the
                                # outcomes inside; calibrated on the test set by sagtwin calibrate);
                                # NaN = no intervals
