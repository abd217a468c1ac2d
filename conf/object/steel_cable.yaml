# Object 2 of the paper: a braided steel cable, stiff, neither homogeneous nor isotropic.
# The paper gives steel's E = 180 GPa, nu = 0.303, but a braided cable bends far more easily than a
# solid steel rod of the same radius: its wires slide on each other. We model it as the paper does,
# with an effective (pre-estimated) modulus: r = 2 mm, L = 0.8 m, E_eff = 5 GPa (docs/physics.md's
# braided-steel-like rod; solid steel would be 36x stiffer). Density 7800 kg/m^3 x a fill factor of
# 0.8 for the strands. Four markers, as in the paper.
defaults:
  - object_schema
  - _self_
name: steel_cable
description: braided steel cable, effective modulus (paper object 2)
length: 0.8
section: circular
radius: 0.002
youngs_modulus: 5.0e9
poisson_ratio: 0.303
density: 6240.0
n_segments: 100
markers: [0.16, 0.32, 0.48, 0.64]
