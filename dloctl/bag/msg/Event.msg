# A loop event (gain change, pause, safety stop, fold guard release, ...).
std_msgs/Header header
uint32 iteration
string text
