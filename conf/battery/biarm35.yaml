# Paper experiment 1 (section V-A): bi-arm 3D shape control, 35 trials with different desired and
# initial shapes. Each seed draws a random attainable target (the true object's equilibrium under
# random gripper poses) and a random initial shape; the paper counts how many end above 1 mm and how
# many fail (> 3 mm), and reports the cosine similarity of predicted vs measured motion (Table II).
description: bi-arm shape control, 35 random attainable targets and initial shapes (paper V-A)
kind: seeds
overrides:
  - task=biarm
  - ui=none
objects: [rubber_band, steel_cable, sheathed_cable]
first_seed: 0
trials: 35
