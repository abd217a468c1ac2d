"""EstimatorInput.jacobian: the previous cycle's Jacobian reaches the estimators as a typed field.

Reference: Algorithm 1 of the paper (the estimate at cycle k refines Γ̂0,k-1 with the Jacobian computed at
it), as dloctl.loop.step.ShapeStep runs it: the Jacobian it computes is kept in LoopState.jac_prev and
handed to the next cycle's estimator.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from dloctl.contracts import EstimatorInput, Frame, JacobianResult, Pose
from dloctl.estimation.start import ShootingStart
from dloctl.loop.step import ShapeStep
from dloctl.rod import Gamma0

EYE = Pose(np.zeros(3), np.eye(3))


def _jacobian(with_end: bool = True) -> JacobianResult:
    return JacobianResult(np.zeros((6, 12)), np.ones(12), np.ones(12, bool), np.zeros((2, 3)), EYE,
                          J_end=np.zeros((6, 12)) if with_end else None)


def _gamma() -> Gamma0:
    return Gamma0(np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))


def _input(**kw: Any) -> EstimatorInput:
    return EstimatorInput(Frame(0.0, np.zeros((2, 3)), 1), np.zeros(6), [EYE, EYE], **kw)


def test_previous_jacobian_is_the_typed_field_only_with_a_previous_estimate_and_its_end_block() -> None:
    jac = _jacobian()
    assert ShootingStart.previous_jacobian(_input(previous=_gamma(), jacobian=jac)) is jac
    assert ShootingStart.previous_jacobian(_input(jacobian=jac)) is None  # t = 0: nothing to refine
    assert ShootingStart.previous_jacobian(_input(previous=_gamma(), jacobian=_jacobian(with_end=False))) is None
    assert ShootingStart.previous_jacobian(_input(previous=_gamma())) is None
    # extra is plugin-specific data: a Jacobian left there is not the loop's previous one
    assert ShootingStart.previous_jacobian(_input(previous=_gamma(), extra={"jacobian": jac})) is None


class _Spy:
    def __init__(self) -> None:
        self.seen: list[EstimatorInput] = []

    def initialize(self, data: EstimatorInput) -> Gamma0:
        self.seen.append(data)
        return _gamma()

    update = initialize


def test_the_shape_step_hands_the_previous_jacobian_and_step_to_the_estimator() -> None:
    step = ShapeStep.__new__(ShapeStep)  # only _estimate's attributes: the estimator and its model
    step.estimator, step.adapting, step.model = _Spy(), False, "model"
    jac, gain_pinv = _jacobian(), np.arange(72.0).reshape(12, 6)
    eps = np.linspace(-1.0, 1.0, 6)
    st: Any = SimpleNamespace(gamma_hat=_gamma(), gamma_next=_gamma(), gain_pinv_prev=gain_pinv, jac_prev=jac,
                              wrenches=None)
    step._estimate(st, Frame(0.0, np.zeros((2, 3)), 1), [EYE, EYE], eps)
    data = step.estimator.seen[-1]
    assert data.jacobian is jac and data.extra == {}
    assert data.step is not None and data.step.shape == (12,) and np.array_equal(data.step, gain_pinv @ eps)
