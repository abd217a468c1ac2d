# Γ̂0 fitted to the measured markers and grippers each cycle (Gauss-Newton on the previous Jacobian).
name: fit
params:
  pose_weight: 0.1
