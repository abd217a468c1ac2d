# Bi-arm 3D shape control (paper experiment 1): both ends held, random attainable target and initial
# shape (seeded), converged when the mean marker error stays below 1 mm for `window` iterations.
defaults:
  - task_schema
  - _self_
name: biarm
arms: 2
target: random
initial: random
tolerance_mm: 1.0
window: 10
timeout_s: 30.0
