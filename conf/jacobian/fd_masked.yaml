# Perturbations fixed to zero on p0 and R0 (a clamped s = 0 end), or on any `fixed` components.
name: fd_masked
params:
  fixed: [p0, R0]
