# Γ̂0 fitted to the measured markers and grippers each cycle (Gauss-Newton on the previous Jacobian).
name: fit
params:
  pose_weight: 0.1  # differs from default: every published battery ran with 0.1; FitConfig's 3.0 gives the same outcomes (README, Design decisions)
