"""The estimator's unknowns as typed specifications (dloctl.estimation.unknowns, docs/estimation.md):
a spec's bounds, neutral value and priors behave; a new unknown added to ``fit`` by one specification
is fitted; an unknown the data do not constrain does not move.

The trial-like tests reuse test_fit_unknowns' set-up (a 0.5 m rubber band, three markers, the s = L
gripper moving slowly in 3D, exact markers of the true equilibrium). References: the true object is
built with a known error (its value is the reference, by construction); the closed forms are stated
where used.
"""

from __future__ import annotations

import dataclasses
import math

import dloctl_plugins.estimators.fit as fit_module
import numpy as np
import pytest
from test_fit_unknowns import END, model, track

from dloctl.contracts import Pose
from dloctl.estimation import EndShift, ModelParameters, Unknown, Unknowns
from dloctl.rod import RodModel
from dloctl.rod.so3 import exp_so3, log_so3


def _torsion(params: ModelParameters, value: np.ndarray) -> ModelParameters:
    """A toy unknown: GJ multiplied by e^τ on top of α."""
    return dataclasses.replace(params, torsion=params.torsion * math.exp(float(value[0])))


def _nothing(params: ModelParameters, value: np.ndarray) -> ModelParameters:
    """A toy unknown that changes nothing: its Gauss–Newton column is exactly zero."""
    return params


def _with(monkeypatch: pytest.MonkeyPatch, spec: Unknown) -> None:
    """``fit`` with one more unknown: its spec appended to the configured ones (the one place to add it)."""
    configured = fit_module.fit_unknowns
    monkeypatch.setattr(fit_module, "fit_unknowns", lambda config, m: (*configured(config, m), spec))


# ---------------------------------------------------------------------- the specification
def test_a_spec_needs_exactly_one_effect_and_a_neutral_value_inside_its_bounds() -> None:
    with pytest.raises(ValueError, match="exactly one of apply"):
        Unknown("x", -1.0, 1.0, 0.1)
    with pytest.raises(ValueError, match="exactly one of apply"):
        Unknown("x", -1.0, 1.0, 0.1, apply=_nothing, end=EndShift("along"))
    with pytest.raises(ValueError, match="lower <= neutral <= upper"):
        Unknown("x", 0.0, 1.0, 0.1, neutral=2.0, apply=_nothing)
    with pytest.raises(ValueError, match="prior_m > 0"):
        Unknown("x", -1.0, 1.0, 0.0, apply=_nothing)
    with pytest.raises(ValueError, match="names must be unique"):
        Unknowns((Unknown("x", -1.0, 1.0, 0.1, apply=_nothing), Unknown("x", -1.0, 1.0, 0.1, apply=_nothing)))


def test_the_vector_packs_specs_by_name_starting_at_their_neutral_values() -> None:
    u = Unknowns((
        Unknown("a", -1.0, 1.0, 0.1, size=2, neutral=0.5, apply=_nothing),
        Unknown("slip", -0.1, 0.1, 0.2, end=EndShift("along")),
        Unknown("b", 0.0, 3.0, 0.3, neutral=1.0, apply=_nothing),
    ))
    assert u.size == 4 and u.values.tolist() == [0.5, 0.5, 0.0, 1.0]
    assert u.get("b").tolist() == [1.0] and u.model_index.tolist() == [0, 1, 3] and u.end_index.tolist() == [2]
    assert u.prior.tolist() == [0.1, 0.1, 0.2, 0.3] and u.extra_rows == 4
    u.get("a")[:] = [0.9, 0.1]  # a view: writing by name writes the vector
    assert u.values.tolist() == [0.9, 0.1, 0.0, 1.0]


def test_a_step_is_clipped_to_the_bounds_and_to_the_per_cycle_limit() -> None:
    u = Unknowns((Unknown("a", -1.0, 1.0, 0.1, size=2, max_step=0.25, apply=_nothing), Unknown("b", 0.0, 2.0, 0.1, apply=_nothing)))
    at = u.values.copy()
    new = u.stepped(at, np.array([0.1, -3.0, 5.0]))
    assert new.tolist() == [0.1, -0.25, 2.0]  # inside; the step limit; b's upper bound


def test_prior_rows_pull_to_the_estimate_to_neutral_and_hold_a_sum() -> None:
    """Rows (linearised at ``at``): random walk prior (estimate − at), anchor (neutral − at), sum −w Σ(at − neutral)."""
    u = Unknowns((
        Unknown("a", -5.0, 5.0, 0.1, size=2, neutral=1.0, anchor_m=2.0, sum_weight=3.0, apply=_nothing),
        Unknown("b", -5.0, 5.0, 0.5, apply=_nothing),
    ))
    u.values = np.array([1.5, 0.5, 0.2])
    at = np.array([1.0, 2.0, 0.0])
    assert u.extra_rows == 3 + 2 + 1
    r = np.zeros(7)
    u.prior_residuals(r, 1, at)
    np.testing.assert_allclose(r, [0.0, 0.05, -0.15, 0.1, 0.0, -2.0, -3.0 * (3.0 - 2.0)], rtol=0, atol=1e-15)
    A = np.zeros((7, 4))
    u.fill_prior_rows(A, 1, 1)
    want = np.zeros((7, 4))
    want[1, 1], want[2, 2], want[3, 3] = 0.1, 0.1, 0.5
    want[4, 1], want[5, 2] = 2.0, 2.0
    want[6, 1:3] = 3.0
    np.testing.assert_array_equal(A, want)


def test_model_parameters_build_the_model_the_rod_api_gives() -> None:
    base = model()
    params = ModelParameters((2.0, 3.0), 1.5, ([0.0, 0.25, 0.5], [1.0, 2.0]), np.array([0.5, 0.0, 0.0]))
    built = params.build(base)
    want = base.scaled(bending=(2.0, 3.0), torsion=1.5).with_profile([0.0, 0.25, 0.5], [1.0, 2.0])
    np.testing.assert_array_equal(built.bending_stiffness, want.bending_stiffness)
    np.testing.assert_array_equal(built.rest_curvature, want.rest_curvature + np.array([0.5, 0.0, 0.0]))
    # a profiled model is built in one call (RodModel.profiled: no scaled copy to share); without a
    # profile the memo of scaled copies (one refresh's models share them) gives the same numbers
    memo: dict[tuple[float, float, float], RodModel] = {}
    again = params.build(base, memo)
    other = dataclasses.replace(params, profile=([0.0, 0.25, 0.5], [1.5, 2.0])).build(base, memo)
    assert not memo
    uniform = dataclasses.replace(params, profile=None)
    first, second = uniform.build(base, memo), uniform.build(base, memo)
    assert len(memo) == 1 and np.array_equal(first.bending_stiffness, second.bending_stiffness)
    np.testing.assert_array_equal(first.bending_stiffness, base.scaled(bending=(2.0, 3.0), torsion=1.5).bending_stiffness)
    np.testing.assert_array_equal(again.bending_stiffness, built.bending_stiffness)
    np.testing.assert_array_equal(other.bending_stiffness[1], built.bending_stiffness[1])
    assert other.bending_stiffness[0, 0] == pytest.approx(1.5 * 2.0 * base.bending_stiffness[0, 0], rel=1e-15)  # rounding only


@pytest.mark.parametrize("kind", ["along", "about"])
def test_an_end_shift_column_is_the_derivative_of_the_end_residual(kind: str) -> None:
    """The residual is (measured end moved by the shift) − model; its derivative in the shift is minus
    the column's model motion. Translation is linear in the shift and exp of a rotation about one axis
    conjugates exactly, so the difference quotient equals the column up to rounding (1e-12)."""
    shift, w, h = EndShift(kind), np.array([0.1] * 3 + [0.05] * 3), 1e-3  # type: ignore[arg-type]
    moved = shift.moved(END, h)
    pos, rot = shift.column(END, w)
    d_pos, d_rot = w[:3] * (moved.p - END.p) / h, w[3:] * log_so3(moved.R @ END.R.T) / h
    got_pos = np.zeros(3) if pos is None else pos
    got_rot = np.zeros(3) if rot is None else rot
    np.testing.assert_allclose(-got_pos, d_pos, atol=1e-12)
    np.testing.assert_allclose(-got_rot, d_rot, atol=1e-12)
    assert shift.moved(Pose(END.p, END.R), 0.0).p.tolist() == END.p.tolist()
    if kind == "about":
        np.testing.assert_allclose(moved.R, END.R @ exp_so3(np.array([0.0, 0.0, h])), atol=1e-15)


# ---------------------------------------------------------------------- in the fit estimator
def test_a_new_unknown_added_by_one_spec_is_fitted(monkeypatch: pytest.MonkeyPatch) -> None:
    """True object: bending ×2 and torsion ×3, i.e. GJ e^τ above α's with τ = log 1.5 (the reference, by
    construction). A torsion unknown added by one spec (nothing else changed) approaches it, and the
    model's markers then fit better than without it. Its random-walk prior is light (0.002 m): the
    torsion of this nearly straight band moves the markers little (with 0.02 m it reached 1.10 of 1.5
    in the 150 cycles; measured)."""
    true = model().scaled(bending=2.0, torsion=3.0)
    plain, misfit_plain = track(true, {"adapt_slip": False, "stiffness_pieces": 1})
    _with(monkeypatch, Unknown("torsion", -2.0, 2.0, 0.002, apply=_torsion, describe=lambda v: math.exp(float(v[0]))))
    est, misfit = track(true, {"adapt_slip": False, "stiffness_pieces": 1})
    found = est.model_unknowns()
    assert found["torsion"] == pytest.approx(1.5, rel=0.15) and found["stiffness_scale"] == pytest.approx(2.0, rel=0.1)
    assert est.model.bending_stiffness[0, 2] == pytest.approx(3.0 * model().bending_stiffness[0, 2], rel=0.15)
    assert misfit < misfit_plain
    assert "torsion" not in plain.model_unknowns()


def test_a_bound_holds_the_new_unknown(monkeypatch: pytest.MonkeyPatch) -> None:
    true = model().scaled(bending=2.0, torsion=3.0)
    _with(monkeypatch, Unknown("torsion", -0.1, 0.1, 0.002, apply=_torsion))
    est, _ = track(true, {"adapt_slip": False, "stiffness_pieces": 1}, cycles=60)
    assert est.unknowns.get("torsion")[0] == pytest.approx(0.1, abs=1e-12)  # pushed against its upper bound


def test_an_unknown_the_data_do_not_constrain_does_not_move(monkeypatch: pytest.MonkeyPatch) -> None:
    """An unknown whose column is zero (it changes nothing the markers or the ends see), on an object
    with errors that move the others (×2 stiffness, a profile, a slip): only its prior rows touch it,
    zero at its estimate, so its step is exactly zero and it stays at its neutral value (0.3, not 0)."""
    true = model().scaled(bending=2.0, torsion=2.0).with_profile([0.0, 0.5 / 3, 1.0 / 3, 0.5], [0.5, 1.0, 2.0])
    _with(monkeypatch, Unknown("inert", -1.0, 1.0, 0.02, neutral=0.3, apply=_nothing, describe=lambda v: float(v[0])))
    est, _ = track(true, {}, cycles=80, slip=(0.01, 0.0))
    found = est.model_unknowns()
    assert found["inert"] == 0.3
    assert abs(found["slip_along_m"]) > 0.005 and max(found["stiffness_profile"]) / min(found["stiffness_profile"]) > 2.0  # the others moved


def test_an_anchor_and_a_step_limit_hold_the_new_unknown_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """The same torsion unknown and object as above over 60 cycles: free, it moves towards log 1.5; with
    a per-cycle step limit of 1e-3 it moves by at most 60 x 1e-3 (and does move); anchored at neutral
    with a weight 50 times its data's pull (1 m per unit against residuals of ~0.02 m), it stays a small
    fraction of the free value."""
    true, params = model().scaled(bending=2.0, torsion=3.0), {"adapt_slip": False, "stiffness_pieces": 1}

    def torsion_after(**settings: float) -> float:
        _with(monkeypatch, Unknown("torsion", -2.0, 2.0, 0.002, apply=_torsion, **settings))  # type: ignore[arg-type]
        est, _ = track(true, params, cycles=60)
        monkeypatch.undo()
        return float(est.unknowns.get("torsion")[0])

    free, limited, anchored = torsion_after(), torsion_after(max_step=1e-3), torsion_after(anchor_m=1.0)
    assert free > 0.2
    assert 0.0 < limited <= 60 * 1e-3 + 1e-12 and limited < free
    assert 0.0 <= anchored < 0.1 * free
