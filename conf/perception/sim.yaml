# Markers read off the simulated object, OptiTrack-like noise (sigma = 0.2 mm per axis).
name: sim
params:
  noise_std_m: 0.0002
