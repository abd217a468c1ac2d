"""Recording runs as ROS bags (rosbags) and reading them back."""
