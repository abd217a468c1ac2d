"""The estimation core shared by estimators (the built-ins and third parties'), docs/estimation.md:

- :mod:`dloctl.estimation.start`: the measured end poses, the marker misfit of a Γ0, the best-fitting
  equilibrium among candidates and the t = 0 shooting start (the paper's protocol);
- :mod:`dloctl.estimation.unknowns`: an estimator's model unknowns as typed specifications
  (:class:`Unknown`) and the vector they pack into (:class:`Unknowns`);
- :mod:`dloctl.estimation.stiffness`: the stiffness scale α, the adapted model, its t = 0 search and
  the Gauss–Newton pieces the ``fit`` and ``force_torque`` estimators share.
"""

from dloctl.estimation.start import (
    DEFAULT_SEED_SCALE,
    CandidateSearch,
    SearchHook,
    ShootingStart,
    best_equilibrium,
    end_poses,
    marker_misfit,
    warm_equilibrium,
)
from dloctl.estimation.stiffness import (
    LOG_STEP,
    REFINE_ITERATIONS,
    SWEEP_STEP,
    AdaptedModel,
    AdaptingStart,
    BranchPoint,
    StiffnessConfig,
    StiffnessSearch,
    damped_step,
    golden_section,
    log_range,
    model_column,
    pose_residuals,
)
from dloctl.estimation.unknowns import EndShift, ModelParameters, Unknown, Unknowns

__all__ = [
    "DEFAULT_SEED_SCALE", "CandidateSearch", "SearchHook", "ShootingStart", "best_equilibrium", "end_poses", "marker_misfit",
    "warm_equilibrium", "LOG_STEP", "REFINE_ITERATIONS", "SWEEP_STEP", "AdaptedModel", "AdaptingStart", "BranchPoint",
    "StiffnessConfig", "StiffnessSearch", "damped_step", "golden_section", "log_range", "model_column", "pose_residuals", "EndShift",
    "ModelParameters", "Unknown", "Unknowns",
]
