# The supervisor's advice after one instant (header.stamp = the instant it was decided from; the
# advice is for the instants after it). y^LIM advised through the twin on a moving horizon (Eq. 1), or the
# operator's held when a safety rule fires.
std_msgs/Header header

Limits limits               # the y^LIM to put in force (the advice, or the operator's when holding)
Limits operator_limits      # the operator's y^LIM at the decision
bool advising               # false: holding the operator's y^LIM (hold_rule says why)
string hold_rule            # the first safety rule that fired ("" while advising); see RULES in
                            # sagtwin_ros/supervisor/trust.py
string[] hold_rules         # every rule that fired
string reason               # one line for people: the predicted gain, or why it holds
bool decided                # a new decision was made at this instant (else the last one is kept)
float64 predicted_gain_tph  # predicted throughput of the advice minus the hold's over the horizon, t/h
float64[] upper_max         # the largest upper bound of the advice's forecast over the horizon [kPa, kW]
uint32 evaluations          # twin free runs evaluated for the decision
uint32 model_version        # version of the mill model the twin used
