# Paper eq. (4); the t = 0 estimate comes from the shooting estimator.
name: vision
params: {}
