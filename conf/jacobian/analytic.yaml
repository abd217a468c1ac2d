# Exact deformation Jacobian: forward sensitivities of the discrete IVP (no step size to tune).
name: analytic
params: {}
