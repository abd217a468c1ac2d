# The stability monitor and the law of one control cycle (NaN: not available this cycle).
std_msgs/Header header
uint32 iteration
float64 sigma_min        # smallest scaled singular value of the Jacobian's force/moment block
float64 fold_margin      # h = sigma_min of the scaled d(end pose)/d(n0, m0) at the estimate (0 at a fold)
bool fold_guarded        # the fold guard changed this cycle's step
bool fold_barrier        # ... its barrier did
float64 cosine           # predicted vs measured marker motion over the window (paper Table II)
float64 gain             # K
float64 stiffness_scale  # the estimator's stiffness factor on the configured model
float64 speed_scale      # common factor the supervisor applied to the twists (1: unclipped)
string supervisor        # what the supervisor limited ("" = nothing)
bool held                # the arms were held this cycle
string hold_reason
