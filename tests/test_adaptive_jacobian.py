"""The adaptive Jacobian's learning (dloctl.control.adaptive) on linear plants whose true Jacobian is known.

Reference values: the plants are y = A u with A chosen here, so the correction to learn is exactly
A − J_model; nothing is taken from the rod model.
"""

from __future__ import annotations

import numpy as np
import pytest

from dloctl.control.adaptive import AdaptiveConfig, Learn, ResponseModel


def _plant(seed: int, n_y: int = 12, n_u: int = 12) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n_y, n_u))
    # a model wrong in structure: the true map rotated in marker space by ~115 degrees in two planes and
    # scaled, so the model's steps point largely the wrong way
    Q = np.eye(n_y)
    for i in (0, 4):
        c, s = np.cos(2.0), np.sin(2.0)
        Q[i:i + 2, i:i + 2] = [[c, -s], [s, c]]
    J_model = 0.7 * Q @ A
    return A, J_model


@pytest.mark.parametrize("learn", list(Learn))
def test_rls_learns_the_true_map_from_excitation(learn: Learn) -> None:
    A, J_m = _plant(1)
    rm = ResponseModel(12, 12, AdaptiveConfig(forgetting=0.95, learn=learn))
    rng = np.random.default_rng(2)
    for _ in range(150):
        x = rng.normal(size=12) * 0.01
        rm.observe(J_m, x, A @ x + rng.normal(size=12) * 1e-5)
    err0 = np.linalg.norm(A - J_m) / np.linalg.norm(A)
    err = np.linalg.norm(A - (J_m + rm.correction(J_m))) / np.linalg.norm(A)
    assert err0 > 0.5
    assert err < 0.01 * err0
    em, ec = rm.relative_errors()
    assert ec < 0.05 < em
    assert rm.weight > 0.95


def test_a_right_model_gets_no_weight_under_noise() -> None:
    A, _ = _plant(3)
    rm = ResponseModel(12, 12, AdaptiveConfig())
    rng = np.random.default_rng(4)
    for _ in range(80):
        x = rng.normal(size=12) * 0.01
        rm.observe(A, x, A @ x + rng.normal(size=12) * 2e-3)  # noise ~20 % of the motion
    # the correction can only fit noise: out of sample it predicts no better than the model
    assert rm.weight < 0.15


def test_a_sudden_change_resets_the_correction() -> None:
    A, J_m = _plant(5)
    rm = ResponseModel(12, 12, AdaptiveConfig(forgetting=0.95))
    rng = np.random.default_rng(6)
    for _ in range(40):
        x = rng.normal(size=12) * 0.01
        rm.observe(J_m, x, A @ x)
    assert rm.weight > 0.9
    x = rng.normal(size=12) * 0.01
    assert rm.observe(J_m, x, A @ x + 0.5) is False  # a jump no map of x explains (a snap-through)
    assert rm.outliers == 1 and rm.weight == 0.0 and not rm.correction(J_m).any()


def _closed_loop(J_model: np.ndarray, A: np.ndarray, adaptive: bool, cycles: int = 400) -> list[float]:
    """Eq. (2) on the plant y = A u: u += K J^† (y* − y) with J the model's or the corrected one."""
    rng = np.random.default_rng(7)
    cfg = AdaptiveConfig(forgetting=0.9)
    rm = ResponseModel(A.shape[0], A.shape[1], cfg)
    u = np.zeros(A.shape[1])
    y_star = A @ rng.normal(size=A.shape[1]) * 0.05
    y_prev, u_prev = A @ u, u.copy()
    errs = []
    for _ in range(cycles):
        y = A @ u + rng.normal(size=A.shape[0]) * 1e-6
        errs.append(float(np.linalg.norm(y_star - y)))
        if adaptive and np.linalg.norm(u - u_prev) > 1e-4:
            rm.observe(J_model, u - u_prev, y - y_prev)
            y_prev, u_prev = y, u.copy()
        J = J_model + (rm.weight * rm.correction(J_model) if adaptive else 0.0)
        step = np.linalg.solve(J.T @ J + 1e-6 * np.eye(J.shape[1]), J.T @ (y_star - y))
        u = u + 0.1 * step
    return errs


@pytest.mark.parametrize("seed", [1, 11, 21])
def test_closed_loop_runs_away_on_the_wrong_model_and_converges_with_the_correction(seed: int) -> None:
    A, J_m = _plant(seed)
    plain = _closed_loop(J_m, A, adaptive=False)
    learned = _closed_loop(J_m, A, adaptive=True)
    assert plain[-1] > plain[0]  # the wrong model's steps make the error grow
    assert learned[-1] < 1e-3 * learned[0]


HETEROGENEOUS = ("object=steel_cable", "robot.params.profile_breaks=[0,0.25,0.6,1]", "robot.params.profile_factors=[0.5,2.0,1.0]")


def _trace(run_dir):
    import json

    return [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_a_structural_error_runs_away_without_the_correction_and_converges_with_it(tmp_path) -> None:
    """The robustness battery's heterogeneous steel cable (three pieces x[0.5, 2, 1] on top of the x2
    stiffness), seed 108, measured in this configuration: with the model's Jacobian (and no map from the
    loop's motion: controller.response off; adaptive runs without it anyway) the error falls to
    8.2 mm, then runs away to 66 mm (stalled); with jacobian=adaptive it converges (0.82 mm). The fit
    estimator keeps the finite-difference columns it was measured with: with its exact columns (the
    default) the adaptive trial of this seed stalls at 13.6 mm (docs/adaptive.md)."""
    from loop_helpers import run_trial

    _, off = run_trial(tmp_path / "off", *HETEROGENEOUS, "seed=108", "estimator.params.columns=fd", "controller.response.enabled=false")
    rows = _trace(tmp_path / "off")
    best = min(r["mean_error_mm"] for r in rows)
    assert off.status == "not_converged" and off.final_mean_error_mm > best + 10.0, (off.final_mean_error_mm, best)
    assert all(not r["jacobian_status"] for r in rows)  # the model's Jacobian records no learning

    _, on = run_trial(tmp_path / "on", *HETEROGENEOUS, "seed=108", "jacobian=adaptive", "estimator.params.columns=fd")
    assert on.status == "converged" and on.final_mean_error_mm < 1.0, on
    status = [r["jacobian_status"] for r in _trace(tmp_path / "on")]
    # it learned: updates counted, and the corrected map predicted the measured motion better than the model
    assert status[-1]["updates"] > 20
    weights = [s["weight"] for s in status]
    assert max(weights) > 0.5
    learned = [s for s in status if s["weight"] > 0]
    assert learned and all(s["corrected_error"] < s["model_error"] for s in learned)
