"""dloctl's error tree.

Every user-facing failure is one of these. Messages name the parameter (or file and key), the offending
value and what would be valid, on one line, so the CLI can print ``str(error)`` and exit.
"""

from __future__ import annotations

__all__ = [
    "DloctlError",
    "ParameterError",
    "ConfigError",
    "PluginError",
    "ConvergenceError",
    "HardwareError",
    "EndOfStream",
]


class DloctlError(Exception):
    """Base class of every error dloctl raises on purpose."""


class ParameterError(DloctlError, ValueError):
    """A numeric argument is out of its valid range (non-positive length, NaN, not a rotation, ...)."""


class ConfigError(DloctlError, ValueError):
    """A composed configuration is invalid: unknown key, wrong type, unknown group option."""


class PluginError(DloctlError, LookupError):
    """A plugin is not installed, fails to load, or breaks its contract."""


class HardwareError(DloctlError, RuntimeError):
    """A robot or sensor could not be reached or reported a fault."""


class EndOfStream(HardwareError):
    """A recorded source (a bag, a run directory) has no more data: the trial ends ``not_converged``
    with the reason "end of stream: ...", not as a fault (nothing went wrong with the arms)."""


class ConvergenceError(DloctlError, RuntimeError):
    """A boundary-value solve did not meet its tolerance.

    Attributes:
        residual: norm of the scaled boundary residual at the last iterate (dimensionless).
        iterations: number of Newton/LM iterations spent (over all continuation steps).
    """

    def __init__(self, message: str, residual: float, iterations: int) -> None:
        super().__init__(f"{message} (residual {residual:.3g} after {iterations} iterations)")
        self.residual = float(residual)
        self.iterations = int(iterations)

