# Per-marker distance between the measured and the target marker positions [mm].
std_msgs/Header header
uint32 iteration
float64[] errors_mm
float64 mean_error_mm
float64 max_error_mm
