# A second simulated object, independent of the controller's Cosserat solver: a discrete elastic rod
# solved by energy minimisation (plugins/robots/der_rod.py, docs/der_rod.md). As with sim_rod, the true
# object is twice as stiff in bending and torsion as the model believes.
name: der_rod
params:
  bending_factor: 2.0
  torsion_factor: 2.0
