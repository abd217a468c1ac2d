# Γ̂0 fitted to the measured markers and grippers each cycle (Gauss-Newton on the previous Jacobian).
# Every parameter has its default (plugins/estimators/fit.py, FitConfig).
name: fit
params: {}
