# Γ̂0 from the wrench at the s = 0 gripper (paper III-B), fused with the markers by default.
# Every parameter has its default (plugins/estimators/force_torque.py, ForceTorqueConfig; docs/force_torque.md).
name: force_torque
params: {}
