"""Pure numerics of the static Cosserat rod: model, IVP, boundary-value solves (SI units).

R maps the rod's local frame to the world; the tangent at rest is local z.
"""

from dloctl.errors import ConvergenceError
from dloctl.rod.ivp import Gamma0, RodShape, RodState, integrate
from dloctl.rod.model import RodModel
from dloctl.rod.shooting import is_stable, solve_clamped_clamped, solve_clamped_free

__all__ = [
    "ConvergenceError",
    "Gamma0",
    "RodModel",
    "RodShape",
    "RodState",
    "integrate",
    "is_stable",
    "solve_clamped_clamped",
    "solve_clamped_free",
]
