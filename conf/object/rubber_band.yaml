# Object 1 of the paper: a square-section rubber band, homogeneous and isotropic, very flexible.
# E = 3.2 MPa and nu = 0.5 are the paper's estimates (section V-C). The section (10 mm x 10 mm), the
# length (0.5 m) and the density (1100 kg/m^3, natural rubber ~ 920-1200) are our choice, consistent
# with the rubber-band case of docs/physics.md. Three markers, as in the paper.
defaults:
  - object_schema
  - _self_
name: rubber_band
description: square-section rubber band (paper object 1)
length: 0.5
section: rectangular
width: 0.01
height: 0.01
youngs_modulus: 3.2e6
poisson_ratio: 0.5
density: 1100.0
n_segments: 100
markers: [0.125, 0.25, 0.375]
