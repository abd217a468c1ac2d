# The simulated object: the true object is twice as stiff in bending and torsion as the model believes.
name: sim_rod
params:
  bending_factor: 2.0
  torsion_factor: 2.0
