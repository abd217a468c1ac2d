"""Jacobian plugins of the core: ``fd`` (all 12 components) and ``fd_masked`` (constrained DOFs fixed).

Registered in the ``dloctl.jacobian`` entry-point group like any third-party plugin.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from dloctl.contracts import JacobianResult, PluginContext, Pose
from dloctl.control.fd import characteristic_scales, fd_jacobian
from dloctl.errors import ConfigError
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PointPlan
from dloctl.validation import spec

__all__ = ["FDJacobian", "FDMaskedJacobian", "FDConfig", "FDMaskedConfig", "parse_mask", "COMPONENTS"]

COMPONENTS = ("p0", "R0", "n0", "m0")
_AXES = ("x", "y", "z")


def parse_mask(fixed: list[str]) -> np.ndarray:
    """(12,) bool mask with False on the ``fixed`` components: a block name (``p0``, ``R0``, ``n0``,
    ``m0``) or one axis of it (``R0.z`` — e.g. a gripper slipping about the rod's axis)."""
    mask = np.ones(12, dtype=bool)
    for item in fixed:
        block, _, axis = str(item).partition(".")
        if block not in COMPONENTS or ("." in str(item) and axis not in _AXES):
            valid = ", ".join(COMPONENTS) + " or one axis like R0.z"
            raise ConfigError(f"jacobian mask entry {item!r} is not a Γ0 component; valid: {valid}")
        b = COMPONENTS.index(block) * 3
        if axis:
            mask[b + _AXES.index(axis)] = False
        else:
            mask[b : b + 3] = False
    return mask


class Scheme(StrEnum):
    forward = "forward"
    central = "central"


@dataclass
class FDConfig:
    """``scheme``: forward (13 IVPs) or central (25 IVPs). ``relative_step``: perturbation as a fraction
    of the characteristic scales (L, 1 rad, EI/L^2, EI/L); default sqrt(eps) for forward, eps^(1/3) for
    central differences. ``fixed``: components whose perturbation is zero."""

    scheme: Scheme = Scheme.forward
    relative_step: float = spec(0.0, ge=0, le=0.1, why="0: the scheme's default")
    fixed: list[str] = field(default_factory=list)


@dataclass
class FDMaskedConfig(FDConfig):
    fixed: list[str] = field(default_factory=lambda: ["p0", "R0"])


class FDJacobian:
    """Finite differences on Γ0 (paper section IV-A), all IVPs in one compiled call."""

    Config = FDConfig

    def __init__(self, config: FDConfig, context: PluginContext | None = None) -> None:
        if config.scheme not in ("forward", "central"):
            raise ConfigError(f"jacobian scheme must be forward or central, got {config.scheme!r}")
        if config.relative_step < 0:
            raise ConfigError(f"jacobian relative_step must be >= 0, got {config.relative_step!r}")
        self.config = config
        self.central = config.scheme == "central"
        self.relative_step = config.relative_step or (6e-6 if self.central else 1.5e-8)
        self.mask = parse_mask(list(config.fixed))
        if context is not None and context.arms == 1:
            self.mask &= parse_mask(["p0", "R0"])  # a clamped s = 0 end cannot move

    def compute(self, model: RodModel, gamma0: Gamma0, plan: PointPlan) -> JacobianResult:
        g = model.grid
        scale = characteristic_scales(model.length, model.characteristic_bending)
        steps = scale * self.relative_step
        k = plan.idx.shape[0]
        J, Je, pts = np.empty((3 * k, 12)), np.empty((6, 12)), np.empty((k, 3))
        pe, Re = np.empty(3), np.empty((3, 3))
        fd_jacobian(
            gamma0.p0, gamma0.R0, gamma0.n0, gamma0.m0, g.h, g.packed, plan.idx, plan.off, steps, self.mask,
            self.central, J, Je, pts, pe, Re,
        )
        # the kernel works in the plan's sorted order; put rows back in the caller's order
        order = plan.order
        if np.any(order != np.arange(k)):
            J_out, pts_out = np.empty_like(J), np.empty_like(pts)
            pts_out[order] = pts
            J_out.reshape(k, 3, 12)[order] = J.reshape(k, 3, 12)
            J, pts = J_out, pts_out
        return JacobianResult(J, scale, self.mask.copy(), pts, Pose(pe, Re), Je)


class FDMaskedJacobian(FDJacobian):
    """``fd`` with constrained components fixed (default p0 and R0: a clamped s = 0 end)."""

    Config = FDMaskedConfig
