# Marker frames read back from a recording: a dloctl bag or run directory, a mocap4ros2 Markers bag, or
# per-marker PointStamped/PoseStamped topics (perception.params.source=..., format=..., topic_map=[...]).
# Every parameter has its default (plugins/perception/replay.py, ReplayPerceptionConfig).
name: replay
params: {}
