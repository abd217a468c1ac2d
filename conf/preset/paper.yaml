# @package _global_
# The paper's method (arXiv 2409.13522, sections III-IV, Algorithm 1), one switch: `dloctl run preset=paper`.
# What each key is, and how the choices the paper leaves open were made: docs/paper_method.md.
defaults:
  - override /estimator: vision   # eq. (4): Γ̂0,k = Γ̂0,k-1 + K J†_{d,k-1} ε_p; t = 0: the shooting estimate (V-B)
  - override /jacobian: fd        # III-A: J_d by finite differences of the IVP, one column per Γ0 component
controller:
  gain: 0.05              # K of eqs. (2) and (4) (unspecified in the paper)
  damping: 1.0e-3         # ε_d of the damped pseudo-inverse (IV-D, unspecified)
  dt_s: 0.1               # the paper's loop with vision: 10 Hz (V-A)
  translation_gain: 10.0  # K_t of eq. (3) [1/s]: K_t dt = 1, the arms reach each target within the period
  rotation_gain: 10.0     # K_a of eq. (3) [1/s]
  settle_translation_m: 0.0   # no settle gate: a new step every cycle (Algorithm 1)
  settle_rotation_rad: 0.0
  step_limit: 1.0         # not the paper's: see docs/paper_method.md
  end_targets: integrated # Algorithm 1: [e_t, e_a] from the IVP of Γ0,k+1
  fold_zone: 0.0          # no fold guard (not in the paper)
  fold_ascent_zone: 0.0
  fold_release_s: 0.0
  shape_gain: 0.0         # no null-space step towards the target's end poses (not in the paper; simulation knowledge)
  divergence:
    enabled: false        # no divergence guard (not in the paper)
  servo:
    enabled: false        # no measured-response servo (not in the paper)
  response:
    enabled: false        # no map from the loop's own motion (not in the paper)
task:
  return_to_best: false   # a trial ends where the method left it (the paper reports the final error)
