std_msgs/Header header
uint32 frame_number
mocap4r2_msgs/Marker[] markers
