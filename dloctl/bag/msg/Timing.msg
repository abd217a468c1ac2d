# Time per phase of one control cycle [ms] and the measured period [s].
std_msgs/Header header
uint32 iteration
string[] phases
float64[] ms
float64 period_s
bool overrun
