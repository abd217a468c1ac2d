# Paper experiment 2 (section V-B): one desired shape reached five times, each from a slightly
# different initial shape (set by hand in the paper; here the reference trial's initial gripper poses
# moved by a seeded random offset within the ball below). The target is the random attainable target
# of seed `reference_seed`, passed to every trial as task.target=points.
description: one target, five perturbed initial shapes (paper V-B)
kind: repeatability
overrides:
  - task=biarm
  - ui=none
objects: [rubber_band, steel_cable, sheathed_cable]
reference_seed: 0
first_seed: 0
trials: 5
initial_perturbation:
  translation_m: 0.02
  rotation_rad: 0.1
