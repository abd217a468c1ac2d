# Clamped single-arm shape control (paper experiment 3): s = 0 clamped at base_pose (tangent along +x),
# one arm holds s = L. The Jacobian keeps only n0 and m0 (the clamped end cannot move).
defaults:
  - task_schema
  - _self_
name: single_arm
arms: 1          # differs from default: one arm holds s = L; s = 0 is clamped at base_pose
target: random
initial: random
base_pose: [0.0, 0.0, 0.0, 0.0, 1.5707963267948966, 0.0]
tolerance_mm: 1.0
window: 10
timeout_s: 30.0
