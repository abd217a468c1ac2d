# Simulation only: the model's analytic Jacobian with its marker rows from the simulated object's own map
# (central differences of its equilibria): what a perfect Jacobian would do (docs/robustness.md).
name: oracle
params: {}
