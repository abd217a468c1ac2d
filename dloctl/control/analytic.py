"""Jacobian plugin ``analytic``: the exact deformation Jacobian from the IVP's forward sensitivities.

One compiled pass integrates the rod and the discrete variational equations of its RKMK4 integrator
(:mod:`dloctl.control.variational`), giving ∂p_c/∂Γ0 at the control points and ∂(p(L), θ(L))/∂Γ0 —
the derivative of exactly what :func:`dloctl.rod.ivp.positions_at` computes, with no step size to tune.
It costs about 2.5 IVPs for the 12 columns (the 3 p0 columns are the identity, the other 9 directions
run four to a SIMD vector), against 13 for forward and 25 for central differences.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dloctl.contracts import JacobianResult, ParameterColumns, ParameterDirections, PluginContext, Pose
from dloctl.control.fd import characteristic_scales
from dloctl.control.jacobians import parse_mask
from dloctl.control.variational import (
    ND,
    NO_POINTS_IDX,
    NO_POINTS_OFF,
    end_block_margins,
    fold_gradient,
    jacobian_and_sensitivities,
    variational_jacobian,
)
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PointPlan, in_plan_order

__all__ = ["AnalyticJacobian", "AnalyticConfig"]

_WRENCH_COLUMNS = np.arange(12) >= 6  # (n0, m0): the columns the fold margin depends on


@dataclass
class AnalyticConfig:
    """``fixed``: Γ0 components whose columns are zero (``p0``, ``R0``, ``n0``, ``m0`` or one axis like
    ``R0.z``), as for ``fd``. With one arm, p0 and R0 are always fixed (a clamped s = 0 end)."""

    fixed: list[str] = field(default_factory=list)


class AnalyticJacobian:
    """Exact J_d = ∂p_c/∂Γ0 and J_end by forward-mode differentiation of the discrete IVP."""

    Config = AnalyticConfig

    def __init__(self, config: AnalyticConfig, context: PluginContext | None = None) -> None:
        self.config = config
        self.mask = parse_mask(list(config.fixed))
        if context is not None and context.arms == 1:
            self.mask &= parse_mask(["p0", "R0"])  # a clamped s = 0 end cannot move
        self._scale_model: RodModel | None = None  # models are immutable: scales cached per instance
        self._scale = np.empty(12)
        self._order: np.ndarray | None = None  # plan.order last seen, and whether it is the identity
        self._identity = True

    def _scales(self, model: RodModel) -> np.ndarray:
        """(12,) column scales of ``model`` (:func:`characteristic_scales`), cached per model: do not modify."""
        if model is not self._scale_model:
            self._scale = characteristic_scales(model.length, model.characteristic_bending)
            self._scale_model = model
        return self._scale

    def compute(self, model: RodModel, gamma0: Gamma0, plan: PointPlan) -> JacobianResult:
        g = model.grid
        k = plan.idx.shape[0]
        J, Je, pts = np.empty((3 * k, 12)), np.empty((6, 12)), np.empty((k, 3))
        pe, Re = np.empty(3), np.empty((3, 3))
        variational_jacobian(
            gamma0.p0, gamma0.R0, gamma0.n0, gamma0.m0, g.h, g.packed, plan.idx, plan.off, self.mask,
            J, Je, pts, pe, Re,
        )
        return self._result(model, plan, J, Je, pts, pe, Re)

    def compute_with(self, model: RodModel, gamma0: Gamma0, plan: PointPlan, directions: ParameterDirections,
                     shape: PointPlan | None = None) -> JacobianResult:
        """:meth:`compute` and, in the same compiled pass, the sensitivities to ``directions`` (at most
        :data:`~dloctl.control.variational.ND` of them; more raise ValueError): the result's
        ``parameters``, and with ``shape`` the positions at its points (``shape_points``). J, J_end and
        the points are :meth:`compute`'s to the last bit, the parameter columns those of
        :func:`~dloctl.control.variational.parameter_sensitivities`, the shape's points
        :func:`~dloctl.rod.ivp.positions_at`'s."""
        g = model.grid
        k = plan.idx.shape[0]
        D = np.ascontiguousarray(directions.forcing, dtype=float)  # the kernel reads them unchecked: shapes first
        T0 = np.ascontiguousarray(directions.initial, dtype=float)
        nd = D.shape[0] if D.ndim == 3 else -1
        if not (0 < nd <= ND and D.shape[1:] == (model.breaks.size - 1, 9) and T0.shape == (12, nd)):
            raise ValueError(f"parameter directions: forcing must be (nd <= {ND}, {model.breaks.size - 1} pieces, 9) and initial "
                             f"(12, nd), got {D.shape} and {T0.shape}")
        J, Je, pts = np.empty((3 * k, 12)), np.empty((6, 12)), np.empty((k, 3))
        Jp, Jpe = np.empty((3 * k, nd)), np.empty((6, nd))
        pe, Re = np.empty(3), np.empty((3, 3))
        sh_idx, sh_off = (NO_POINTS_IDX, NO_POINTS_OFF) if shape is None else (shape.idx, shape.off)
        if sh_idx.shape[0] and not 0 <= sh_idx[-1] < g.h.shape[0]:  # the kernel reads them unchecked
            raise ValueError(f"the shape plan locates points on step {int(sh_idx[-1])}, beyond this model's {g.h.shape[0]} steps "
                             "(a plan of another grid: plan_points(model, s) on this model)")
        sh = np.empty((sh_idx.shape[0], 3))
        jacobian_and_sensitivities(
            gamma0.p0, gamma0.R0, gamma0.n0, gamma0.m0, g.h, g.packed, plan.idx, plan.off, self.mask,
            J, Je, pts, pe, Re, g.layout.piece, D, T0, Jp, Jpe, sh_idx, sh_off, sh,
        )
        res = self._result(model, plan, J, Je, pts, pe, Re)
        res.parameters = ParameterColumns(directions, Jp if self._identity else in_plan_order(Jp, plan.order), Jpe, plan)
        if shape is not None:  # as positions_at returns them: in the shape plan's order
            res.shape_points = np.empty_like(sh)
            res.shape_points[shape.order] = sh
        return res

    def _result(self, model: RodModel, plan: PointPlan, J: np.ndarray, Je: np.ndarray, pts: np.ndarray,
                pe: np.ndarray, Re: np.ndarray) -> JacobianResult:
        """The kernel's outputs (arclength order) as a result in the plan's order."""
        k = plan.idx.shape[0]
        order = plan.order
        if order is not self._order:  # the loop reuses one plan: compare its order once
            self._order, self._identity = order, bool(np.all(order == np.arange(k)))
        if not self._identity:  # the kernel works in arclength order; return the plan's order
            J, pts = in_plan_order(J, order), in_plan_order(pts, order)
        return JacobianResult(J, self._scales(model).copy(), self.mask.copy(), pts, Pose(pe, Re), Je)

    def end_margins(self, model: RodModel, p0: np.ndarray, R0s: np.ndarray, n0s: np.ndarray, m0s: np.ndarray) -> np.ndarray:
        """The fold margin h (:func:`dloctl.control.fold.fold_margin`) of :meth:`compute`'s J_end at each
        of k initial values (p0 (3,) shared, ``R0s`` (k, 3, 3), ``n0s``/``m0s`` (k, 3) [N, N m]), in one
        compiled pass over the (n0, m0) columns alone, without control points: the same numbers to the last
        bit (h does not depend on p0: p feeds nothing back)."""
        g, out = model.grid, np.empty(R0s.shape[0])
        end_block_margins(p0, R0s, n0s, m0s, g.h, g.packed, self.mask & _WRENCH_COLUMNS, self._scales(model), model.length, out)
        return out

    def fold_gradient(self, model: RodModel, gamma0: Gamma0, J_end: np.ndarray, scale: np.ndarray, rel_step: float) -> np.ndarray:
        """(12,) ∂h/∂z of the fold margin over the coordinates z = Γ0 / ``scale`` (zero on fixed columns) from
        :meth:`compute`'s ``J_end`` at ``gamma0`` and one compiled end pass at Γ0 + ``rel_step`` w
        (dloctl.control.fold, "Gradient")."""
        g, out = model.grid, np.empty(12)
        fold_gradient(gamma0.p0, gamma0.R0, gamma0.n0, gamma0.m0, g.h, g.packed, self.mask, np.ascontiguousarray(J_end, dtype=float),
                      np.ascontiguousarray(scale, dtype=float), model.length, float(rel_step), out)
        return out

    def warm_end_margins(self) -> None:
        """Compile (or load) :meth:`end_margins`' and :meth:`fold_gradient`'s kernels now, not in a real-time
        cycle: an empty batch and an empty grid (the kernels' argument types; they read nothing)."""
        e2, e3 = np.empty((0, 0)), np.empty((0, 3))
        end_block_margins(np.zeros(3), np.empty((0, 3, 3)), e3, e3, np.empty(0), e2, self.mask & _WRENCH_COLUMNS,
                          np.ones(12), 1.0, np.empty(0))
        fold_gradient(np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), np.empty(0), e2, self.mask, np.zeros((6, 12)), np.ones(12), 1.0,
                      1e-5, np.empty(12))
