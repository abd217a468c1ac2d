# Franka arms through franky (robot=franka); parameters and frames in plugins/robots/franka.py and
# docs/franka.md. Give the cell's arms on the command line or in a copy of this file, e.g.
#   robot.params.arms='[{host: 172.16.0.2, holds: s0, base_pose: [0,0,0,0,0,0]},
#                       {host: 172.16.0.3, holds: sL, base_pose: [0.8,0,0,0,0,3.14159]}]'
# task=single_arm takes one arm with holds: sL (s = 0 is clamped at task.base_pose).
name: franka
params: {}
