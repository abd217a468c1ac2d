# The rod's initial values Γ0 = (p0, R0, n0, m0) at s = 0, world frame, SI units.
# R0 maps the rod's local frame to the world (rest tangent: local z); n0, m0 are the force and moment
# the part beyond s = 0 exerts on the part before it (dloctl docs/physics.md).
std_msgs/Header header
uint32 iteration
float64[3] p0          # [m]
float64[3] rotvec_r0   # rotation vector of R0 [rad]
float64[3] n0          # [N]
float64[3] m0          # [N m]
