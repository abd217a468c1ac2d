# Object 3 of the paper: a braided steel cable in a polymer sheath, smaller radius, more flexible;
# a composite whose stiffness is measured rather than derived, so it is given as explicit values.
# Our choice: outer radius 1.5 mm, L = 0.7 m. EI = 0.03 N m^2 (a 1 mm steel core at an effective
# 2 GPa plus the sheath), GJ = 0.02 N m^2 (torsion of a stranded core is softer than 2 I G), EA = 3e4 N,
# GA = 1e4 N; linear density 0.035 kg/m (steel core plus PVC sheath). Four markers, as in the paper.
defaults:
  - object_schema
  - _self_
name: sheathed_cable
description: sheathed braided steel cable, measured stiffness (paper object 3)
length: 0.7
section: stiffness
bending_stiffness: [0.03, 0.03]
torsional_stiffness: 0.02
axial_stiffness: 3.0e4
shear_stiffness: 1.0e4
linear_density: 0.035
n_segments: 100
markers: [0.14, 0.28, 0.42, 0.56]
