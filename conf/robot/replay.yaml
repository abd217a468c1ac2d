# The arms of a recording (robot.params.source=BAG_OR_RUN): recorded gripper poses in, commands kept, nothing sent.
# `dloctl replay` chooses it; every parameter has its default (plugins/robots/replay.py, ReplayRobotConfig).
name: replay
params: {}
