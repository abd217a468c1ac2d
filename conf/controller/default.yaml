# Paper eqs. (2)-(3). Gains are dimensionless thanks to the Jacobian's column scaling, so the same
# values serve a rubber band and a steel cable.
defaults:
  - controller_schema
  - _self_
gain: 0.05         # K, per cycle (0.1 converges faster but snaps more objects through folds)
gain_min: 0.01
gain_max: 0.5
gain_step: 0.01
damping: 1.0e-3    # epsilon_d of the damped pseudo-inverse
translation_gain: 20.0   # K_t [1/s]
rotation_gain: 20.0      # K_a [1/s]
dt_s: 0.01               # 100 Hz control period
safety:
  max_speed_m_s: 0.10
  max_angular_speed_rad_s: 0.6
  sigma_min: 1.0e-6
  stale_timeout_s: 0.5
# the measured-response servo (docs/robustness.md): near the target, a stalled model law probes the
# object's Jacobian and steps with it; off by default (measured there)
servo:
  enabled: false
# the object's own map fitted over a window of the loop's measured motion: eq. (2) steps with it where
# the model's map mispredicts the object's motion (docs/robustness.md, "The object's map from the loop's
# own motion"); the servo above needs it off
response:
  enabled: true
