# Paper experiment 3 (section V-C): s = 0 clamped, one arm holds s = L; the Jacobian perturbs only n0
# and m0 (fd_masked keeps p0 and R0 fixed). Random attainable targets and initial shapes per seed.
description: clamped single-arm shape control, fd_masked Jacobian (paper V-C)
kind: seeds
overrides:
  - task=single_arm
  - jacobian=fd_masked
  - ui=none
objects: [rubber_band, steel_cable, sheathed_cable]
first_seed: 0
trials: 10
