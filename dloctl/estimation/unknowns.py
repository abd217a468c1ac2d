"""The estimator's unknowns as typed specifications, and the vector they pack into.

An :class:`Unknown` declares one model unknown of an estimator the way a structured config declares a
field: its bounds, its neutral value (where it starts, the value of a configured model that is right),
its priors (a random walk on the per-cycle change, an optional anchor at the neutral value), an optional
per-cycle step limit, and how it acts: on the model (``apply``, on :class:`ModelParameters`, its
Gauss–Newton column a finite difference of step ``step``) or on the measured s = L end pose (``end``,
an :class:`EndShift`, its column analytic). :class:`Unknowns` packs a tuple of them into one vector
in spec order; code reaches a component by the spec's name, never by an index (docs/estimation.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from dloctl.contracts import Pose
from dloctl.rod import RodModel
from dloctl.rod.so3 import exp_so3

__all__ = ["ModelParameters", "EndShift", "Unknown", "Unknowns"]


@dataclass(frozen=True, eq=False)
class ModelParameters:
    """What the unknowns change in the configured model: factors on (EIx, EIy) and on GJ, a stiffness
    profile (breaks [m] from 0 to L, one factor per piece; None: none) and a rest curvature added to
    the configured one (local frame [1/m]; None: none). :meth:`build` applies them in that order."""

    bending: tuple[float, float] = (1.0, 1.0)
    torsion: float = 1.0
    profile: tuple[list[float], list[float]] | None = None
    rest_curvature: np.ndarray | None = None

    def build(self, base: RodModel, scaled: dict[tuple[float, float, float], RodModel] | None = None) -> RodModel:
        """``base`` with these parameters: stiffness scaled, then the profile, then the rest curvature.
        A profile on a homogeneous ``base`` is built in one call (:meth:`RodModel.profiled`, the same
        numbers); otherwise ``scaled`` memoises the scaled copies of ``base`` by their factors (EIx, EIy,
        GJ): the models of one refresh share them (the same numbers; a copy is never modified)."""
        if self.profile is not None and base.breaks.size == 2:  # the per-cycle case: one call, same numbers
            return base.profiled(*self.profile, bending=self.bending, torsion=self.torsion, rest_curvature=self.rest_curvature)
        key = (self.bending[0], self.bending[1], self.torsion)
        model = None if scaled is None else scaled.get(key)
        if model is None:
            model = base.scaled(bending=self.bending, torsion=self.torsion)
            if scaled is not None:
                scaled[key] = model
        if self.profile is not None:
            model = model.with_profile(*self.profile)
        if self.rest_curvature is not None:  # on top of each piece's configured rest curvature
            model = model.with_options(rest_curvature=model.rest_curvature + self.rest_curvature)
        return model


@dataclass(frozen=True)
class EndShift:
    """An unknown that moves the measured s = L rod end in its gripper: a translation ``along`` [m] or a
    rotation ``about`` [rad] the gripper frame's axis ``axis`` (0, 1, 2 = x, y, z)."""

    kind: Literal["along", "about"]
    axis: int = 2

    def moved(self, pose: Pose, value: float) -> Pose:
        """Where the rod end sits when its gripper is at ``pose`` and the unknown is ``value``."""
        if self.kind == "along":
            return Pose(pose.p + value * pose.R[:, self.axis], pose.R)
        turn = np.zeros(3)
        turn[self.axis] = value
        return Pose(pose.p, pose.R @ exp_so3(turn))

    def column(self, end: Pose, weights: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(position rows (3,), rotation rows (3,)) of the end-pose residual's column, weighted by
        ``weights`` (6,): the model's end seen to move by minus the shift; None for a block it leaves."""
        axis = end.R[:, self.axis]
        if self.kind == "along":
            return -weights[:3] * axis, None
        return None, -weights[3:] * axis


@dataclass(frozen=True)
class Unknown:
    """One model unknown (``size`` components sharing these settings; units those of the unknown).

    ``prior_m``: residual [m] that a per-cycle change of one unit costs (the random-walk prior row);
    ``anchor_m``: residual [m] that one unit away from ``neutral`` costs (0: no such row);
    ``max_step``: largest change of a component per Gauss–Newton step, one per cycle by default (inf: none); ``sum_weight``: weight of one row
    holding the components' sum at ``size`` x ``neutral`` (0: none; a profile's pieces, whose uniform
    part another unknown carries); ``step``: the finite-difference step of a model column;
    ``describe``: the value reported by ``model_unknowns()`` under ``name`` (None: not reported);
    ``sensitivity``: for a model unknown, (model in use, its values) -> (size, n_pieces, 9), the
    derivative of each piece's (Kse^-1, Kbt^-1, u*) with respect to each component at the model's values
    (local frame): what the exact columns integrate (``columns=exact``; None: its column is a finite
    difference in either mode)."""

    name: str
    lower: float
    upper: float
    prior_m: float
    size: int = 1
    neutral: float = 0.0
    step: float = 0.05
    anchor_m: float = 0.0
    max_step: float = math.inf
    sum_weight: float = 0.0
    apply: Callable[[ModelParameters, np.ndarray], ModelParameters] | None = field(default=None, repr=False)
    end: EndShift | None = None
    describe: Callable[[np.ndarray], Any] | None = field(default=None, repr=False)
    sensitivity: Callable[[RodModel, np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.sensitivity is not None and self.apply is None:
            raise ValueError(f"unknown {self.name!r}: a sensitivity is a model unknown's (it needs apply)")
        if (self.apply is None) == (self.end is None):
            raise ValueError(f"unknown {self.name!r}: needs exactly one of apply (the model) or end (the end pose)")
        if self.size < 1 or not self.lower <= self.neutral <= self.upper:
            raise ValueError(f"unknown {self.name!r}: needs size >= 1 and lower <= neutral <= upper, got {self!r}")
        if self.prior_m <= 0 or self.anchor_m < 0 or self.max_step <= 0 or self.step <= 0:
            raise ValueError(f"unknown {self.name!r}: needs prior_m > 0, anchor_m >= 0, max_step > 0, step > 0")


class Unknowns:
    """A tuple of :class:`Unknown` packed into one vector, in spec order.

    ``values`` is the estimate; ``model_values`` the values the model in use was built at (an end-pose
    unknown's model value is its estimate at once: it changes no model). Per-component arrays
    ``lower``, ``upper``, ``step``, ``prior`` follow the same order."""

    def __init__(self, specs: tuple[Unknown, ...]) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"unknowns: names must be unique, got {names}")
        self.specs = specs
        self.slices: dict[str, slice] = {}
        start = 0
        for s in specs:
            self.slices[s.name] = slice(start, start + s.size)
            start += s.size
        self.size = start

        def per_component(get: Callable[[Unknown], float]) -> np.ndarray:
            return np.array([get(s) for s in specs for _ in range(s.size)], dtype=float)

        self.lower, self.upper = per_component(lambda s: s.lower), per_component(lambda s: s.upper)
        self.step, self.prior = per_component(lambda s: s.step), per_component(lambda s: s.prior_m)
        self.neutral, self.max_step = per_component(lambda s: s.neutral), per_component(lambda s: s.max_step)
        self.model_index = np.array([i for s in specs if s.apply is not None for i in range(self.size)[self.slices[s.name]]], dtype=int)
        self.end_index = np.array([i for s in specs if s.end is not None for i in range(self.size)[self.slices[s.name]]], dtype=int)
        self.anchored = [s for s in specs if s.anchor_m > 0]
        self.summed = [s for s in specs if s.sum_weight > 0]
        self.extra_rows = self.size + sum(s.size for s in self.anchored) + len(self.summed)
        self.values = self.neutral.copy()
        self.model_values = self.neutral.copy()
        self._step_limited = bool(np.isfinite(self.max_step).any())  # fixed by the specs: decided once
        # the prior rows' (row, column) offsets from fill_prior_rows' ``row``, ``col`` and their weights
        # (fixed by the specs, so built once; every cycle writes them into its Gauss-Newton matrix)
        rows, cols, vals = [np.arange(self.size)], [np.arange(self.size)], [self.prior]
        r = self.size
        for s in self.anchored:
            sl = self.slices[s.name]
            rows.append(r + np.arange(s.size))
            cols.append(np.arange(sl.start, sl.stop))
            vals.append(np.full(s.size, s.anchor_m))
            r += s.size
        for s in self.summed:
            sl = self.slices[s.name]
            rows.append(np.full(s.size, r))
            cols.append(np.arange(sl.start, sl.stop))
            vals.append(np.full(s.size, s.sum_weight))
            r += 1
        self._prior_rows, self._prior_cols = np.concatenate(rows).astype(int), np.concatenate(cols).astype(int)
        self._prior_weights = np.concatenate(vals).astype(float)

    def get(self, name: str, vector: np.ndarray | None = None) -> np.ndarray:
        """The components of unknown ``name`` in ``vector`` (default: the estimate), a view."""
        return (self.values if vector is None else vector)[self.slices[name]]

    def parameters(self, params: ModelParameters, vector: np.ndarray | None = None) -> ModelParameters:
        """``params`` changed by every model unknown at ``vector`` (default: the model's values)."""
        v = self.model_values if vector is None else vector
        for s in self.specs:
            if s.apply is not None:
                params = s.apply(params, v[self.slices[s.name]])
        return params

    def column_vectors(self, index: np.ndarray | None = None) -> list[np.ndarray]:
        """For each model component of ``index`` (default ``model_index``): the model's values with it
        grown by its step."""
        out = []
        for i in self.model_index if index is None else index:
            v = self.model_values.copy()
            v[i] += self.step[i]
            out.append(v)
        return out

    def moved(self) -> float:
        """Largest change of a model component since the model was built, in units of its step (0 without any)."""
        i = self.model_index
        if not i.size:
            return 0.0
        return float(np.abs((self.values[i] - self.model_values[i]) / self.step[i]).max())

    def end_pose(self, pose: Pose) -> Pose:
        """Where the end-pose unknowns (at their model values) put the rod end held at ``pose``."""
        for s in self.specs:
            if s.end is not None:
                pose = s.end.moved(pose, float(self.model_values[self.slices[s.name]][0]))
        return pose

    def end_columns(self, end: Pose, weights: np.ndarray) -> list[tuple[int, np.ndarray | None, np.ndarray | None]]:
        """(component, position rows, rotation rows) of each end-pose unknown (see :meth:`EndShift.column`)."""
        return [(self.slices[s.name].start, *s.end.column(end, weights)) for s in self.specs if s.end is not None]

    def fill_prior_rows(self, A: np.ndarray, row: int, col: int) -> None:
        """The prior rows' entries of ``A``: random walk (one per component), anchors, then sums, from
        ``row``; the unknowns' columns start at ``col``."""
        A[row + self._prior_rows, col + self._prior_cols] = self._prior_weights

    def prior_residuals(self, r: np.ndarray, row: int, at: np.ndarray) -> None:
        """The prior rows' residuals linearised at ``at`` (random walk to the estimate, anchors to
        the neutral values, sums to ``size`` x neutral), from ``row``."""
        n = self.size
        if n:
            r[row : row + n] = self.prior * (self.values - at)
        row += n
        for s in self.anchored:
            r[row : row + s.size] = s.anchor_m * (s.neutral - at[self.slices[s.name]])
            row += s.size
        for s in self.summed:
            r[row] = -s.sum_weight * float(at[self.slices[s.name]].sum() - s.size * s.neutral)
            row += 1

    def stepped(self, at: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """The estimate after the step ``dx`` from ``at``: within each component's per-cycle step of the
        current estimate (where one is set) and within the bounds."""
        new = at + dx
        # np.clip(x, lo, hi) is minimum(maximum(x, lo), hi) elementwise (NaN kept), at a third of its cost here
        if self._step_limited:
            new = np.minimum(np.maximum(new, self.values - self.max_step), self.values + self.max_step)
        return np.minimum(np.maximum(new, self.lower), self.upper)

    def describe(self, vector: np.ndarray | None = None) -> dict[str, Any]:
        """``{name: reported value}`` of the unknowns that report one, in spec order."""
        return {s.name: s.describe(self.get(s.name, vector)) for s in self.specs if s.describe is not None}
