"""Rod test cases shared by several test modules."""

from __future__ import annotations

import numpy as np

from dloctl.rod import Gamma0, RodModel
from dloctl.rod.so3 import exp_so3


def bent_twisted_case(n_segments: int = 100) -> tuple[RodModel, Gamma0]:
    """Anisotropic (EIx != EIy), precurved and pretwisted rod under gravity with a base wrench that bends
    it out of plane: 2.5 rad between the end frames (2.7 rad along the arc), curvature up to 7.6 1/m,
    axial strain ~2e-3."""
    model = RodModel.from_stiffness(
        0.6,
        bending_stiffness=(0.02, 0.035),
        torsional_stiffness=0.015,
        axial_stiffness=200.0,
        linear_density=0.05,
        rest_curvature=(0.8, -0.5, 1.2),
        n_segments=n_segments,
    )
    R0 = exp_so3(np.array([0.3, -0.5, 0.2]))
    gamma0 = Gamma0(np.array([0.1, 0.2, 0.3]), R0, np.array([0.05, -0.08, 0.15]), np.array([0.04, 0.03, -0.02]))
    return model, gamma0
