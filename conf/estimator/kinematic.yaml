# Γ̂0 on the model's equilibrium at the measured gripper poses: p0, R0 from the s = 0 end, n0, m0 by
# Gauss-Newton steps on the previous Jacobian's s = L block. Initial estimate by shooting (paper).
name: kinematic
params:
  max_steps: 3
