int8 USE_NAME=0
int8 USE_INDEX=1
int8 USE_BOTH=2

int8 id_type
int32 marker_index
string marker_name
geometry_msgs/Point translation
