# One measured sample of the mill, as the DCS bridge publishes it.
std_msgs/Header header

uint8 QUALITY_GOOD=0
uint8 QUALITY_UNCERTAIN=1
uint8 QUALITY_BAD=2
uint8 QUALITY_STALE=3

ControlledVariables cv
ManipulatedVariables mv
Setpoints sp
Limits limits
bool expert_online   # the expert control system is in command
bool mill_running    # the mill motor is running
uint8 quality        # worst tag quality in this sample, one of QUALITY_*
