# Model errors a real cable has beyond a uniform stiffness scale (docs/robustness.md). Every case runs
# the bi-arm battery's 35 seeded trials on top of the default errors (true object 2x stiffer in bending
# and torsion, 0.2 mm marker noise) with one more error at the magnitude a real set-up has; `combined`
# has all of them at half that magnitude. Each case is a sweep of its own
# (runs/sweeps/robustness-<case>_<object>); the command ends with one comparison table. Magnitudes
# drawn per trial (markers, length, weight, grasp) are uniform in +-the value, from the trial's seed.
# Seeds 100-134: none of them was used to choose a default (those were 0-34).
description: model errors beyond stiffness, one per case, 35 bi-arm trials each
kind: seeds
overrides:
  - task=biarm
  - ui=none
objects: [steel_cable, rubber_band, sheathed_cable]
first_seed: 100
trials: 35
cases:
  baseline: []  # the uniform x2 stiffness error alone
  heterogeneous:  # three unequal pieces (not the estimator's thirds), factors across the stated range [0.5, 2]
    - robot.params.profile_breaks=[0,0.25,0.6,1]
    - robot.params.profile_factors=[0.5,2.0,1.0]
  anisotropy:
    - robot.params.anisotropy=1.5
  rest_curvature:  # set from a spool: 2 1/m about the local x axis
    - robot.params.rest_curvature=[2.0,0.0,0.0]
  markers:  # each marker glued up to 5 mm off its configured arclength
    - robot.params.marker_arclength_error_m=0.005
  length:
    - robot.params.length_error=0.01
  weight:
    - robot.params.weight_error=0.2
  grasp:  # each end up to 3 mm and 3 degrees (per axis) off its TCP
    - robot.params.grasp_offset_m=0.003
    - robot.params.grasp_offset_rad=0.0524
  plastic:  # the rest curvature creeps towards the current one, time constant 30 s (about a trial)
    - robot.params.creep_time_s=30
  slip:  # the s = L end slips 1.5 cm along and pi/2 about its axis over the first 5 s
    - robot.params.slip_along_m=0.015
    - robot.params.slip_about_rad=1.5708
  combined:  # all of the above at half magnitude (the factors' logarithms halved)
    - robot.params.profile_breaks=[0,0.25,0.6,1]
    - robot.params.profile_factors=[0.707,1.414,1.0]
    - robot.params.anisotropy=1.25
    - robot.params.rest_curvature=[1.0,0.0,0.0]
    - robot.params.marker_arclength_error_m=0.0025
    - robot.params.length_error=0.005
    - robot.params.weight_error=0.1
    - robot.params.grasp_offset_m=0.0015
    - robot.params.grasp_offset_rad=0.0262
    - robot.params.creep_time_s=60
    - robot.params.slip_along_m=0.0075
    - robot.params.slip_about_rad=0.7854
