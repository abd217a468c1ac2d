"""controller.response (dloctl.control.response): the object's map fitted over a window of the loop's
own measured motion, the model's map its prior, a dither for excitation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from loop_helpers import run_config, run_trial

from dloctl.config import ResponseConfig, validate_controller
from dloctl.contracts import Pose
from dloctl.control.response import ResponseMap
from dloctl.errors import ConfigError
from dloctl.rod.so3 import exp_so3

L = 0.8  # object length [m] of the linear plants
HETEROGENEOUS = ("object=steel_cable", "robot.params.profile_breaks=[0,0.25,0.6,1]", "robot.params.profile_factors=[0.5,2.0,1.0]")


def _plant(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A linear plant's true map J_true (12 marker coordinates, 12 gripper coordinates, physical units)
    and a model map that is wrong by as much as J_true itself, in a random direction."""
    rng = np.random.default_rng(seed)
    su = np.tile(np.array([L] * 3 + [1.0] * 3), 2)
    J_true = rng.normal(0.0, 0.5, (12, 12)) * L / su  # scaled entries of order 0.5
    J_model = J_true + rng.normal(0.0, 0.5, (12, 12)) * L / su
    return J_true, J_model


def _drive(rm: ResponseMap, J_true: np.ndarray, J_model: np.ndarray, cycles: int, noise: float, seed: int = 1,
           drift: np.ndarray | None = None) -> list[np.ndarray | None]:
    """Closes a loop around the plant y = y0 + J_true u + noise: the grippers follow the dithered
    targets exactly (a slow drift of the nominal pose, ``drift`` [per cycle], on top); returns the fits."""
    rng = np.random.default_rng(seed)
    poses = [Pose(np.array([0.0, 0.0, 0.5]), np.eye(3)), Pose(np.array([0.6, 0.0, 0.5]), np.eye(3))]
    ref = [Pose(p.p.copy(), p.R.copy()) for p in poses]
    y0 = rng.normal(0.0, 0.1, 12)
    fits = []
    for _ in range(cycles):
        u = np.concatenate([np.concatenate([g.p - r.p, _rotvec(g.R @ r.R.T)]) for g, r in zip(poses, ref, strict=True)])
        y = y0 + J_true @ u + rng.normal(0.0, noise, 12)
        rm.observe(poses, y.reshape(4, 3))
        fits.append(rm.fit(J_model))
        targets = poses if drift is None else [Pose(g.p + drift[6 * i:6 * i + 3], exp_so3(drift[6 * i + 3:6 * i + 6]) @ g.R)
                                               for i, g in enumerate(poses)]
        poses = rm.dithered(targets, 20.0)
    return fits


def _rotvec(R: np.ndarray) -> np.ndarray:
    from dloctl.rod.so3 import log_so3

    return log_so3(R)


def _scaled_error(J: np.ndarray, J_ref: np.ndarray) -> float:
    su = np.tile(np.array([L] * 3 + [1.0] * 3), 2)
    return float(np.linalg.norm((J - J_ref) * su) / np.linalg.norm(J_ref * su))


def test_learns_a_linear_plants_map_the_wrong_model_cannot_give() -> None:
    """Reference: the plant's own J_true. The model's map is 100 % off (scaled Frobenius); after 200
    cycles of dither (1 mm at a 20 mm error) with 0.2 mm marker noise the fit is within 10 % of J_true."""
    J_true, J_model = _plant()
    assert _scaled_error(J_model, J_true) > 0.8
    rm = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    fits = _drive(rm, J_true, J_model, 200, noise=2e-4)
    assert fits[rm.c.min_samples - 2] is None and fits[-1] is not None  # no fit before min_samples readings
    assert _scaled_error(fits[-1], J_true) < 0.1, _scaled_error(fits[-1], J_true)
    assert rm.tau > 0.1  # the window shows the model's error
    assert rm.status()["samples"] == 200 and rm.status()["dither_mm"] == pytest.approx(1.0)


def test_a_right_model_keeps_its_map() -> None:
    """Where the model's map predicts the window's motion to within the noise, the fit is the model's
    (τ at its floor): the noise does not make a right map wrong."""
    J_true, _ = _plant()
    rm = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    fits = _drive(rm, J_true, J_true, 200, noise=2e-4)
    assert rm.tau == pytest.approx(rm.c.tau_min)
    assert _scaled_error(fits[-1], J_true) < 0.02, _scaled_error(fits[-1], J_true)
    # without the prior's weight (the same data fitted as a plain least squares) the error is larger
    plain = ResponseMap(ResponseConfig(enabled=True, tau_min=100.0), arms=2, n_markers=4, length=L)
    fits_plain = _drive(plain, J_true, J_true, 200, noise=2e-4)
    assert _scaled_error(fits_plain[-1], J_true) > 2 * _scaled_error(fits[-1], J_true)


def test_the_window_drops_readings_far_from_the_current_pose() -> None:
    """window_m: a reading more than 20 mm from the current gripper pose is dropped (a secant over a
    long path is no local map); min_samples are kept however far."""
    J_true, J_model = _plant()
    rm = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    drift = np.zeros(12)
    drift[0] = 1e-3  # 1 mm per cycle along x for the s = 0 gripper: 20 mm in 20 cycles
    _drive(rm, J_true, J_model, 100, noise=2e-4, drift=drift)
    assert rm.c.min_samples <= rm.samples <= 23, rm.samples
    still = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    _drive(still, J_true, J_model, 300, noise=2e-4)
    assert still.samples == still.c.window  # standing still: the window fills to its cap


def test_the_dither_is_bounded_reproducible_and_off_at_zero() -> None:
    rm = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    poses = [Pose(np.zeros(3), np.eye(3)), Pose(np.ones(3), np.eye(3))]
    total = np.zeros(3)
    for mean_mm in (500.0, 20.0, 0.5, float("nan")):
        for _ in range(8):
            out = rm.dithered(poses, mean_mm)
            total += out[0].p - poses[0].p
            assert np.all(np.abs(rm._offset[:3]) <= rm.c.dither_max_m + 1e-15)
        a = min(rm.c.dither_max_m, max(rm.c.dither_min_m, rm.c.dither_ratio * mean_mm * 1e-3)) if mean_mm == mean_mm else rm.c.dither_min_m
        assert rm.dither_m == pytest.approx(a)
        np.testing.assert_allclose(np.abs(total), a, rtol=1e-12)  # the increments sum to the current offset
    again = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    first = [rm_.p for rm_ in ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L).dithered(poses, 20.0)]
    assert all(np.array_equal(a, b.p) for a, b in zip(first, again.dithered(poses, 20.0), strict=True))  # seeded
    off = ResponseMap(ResponseConfig(enabled=True, dither_ratio=0.0), arms=2, n_markers=4, length=L)
    assert all(np.array_equal(o.p, p.p) and np.array_equal(o.R, p.R) for o, p in zip(off.dithered(poses, 20.0), poses, strict=True))


@pytest.mark.parametrize(("overrides", "key"), [
    ({"dither_min_m": 0.005}, "controller.response.dither_min_m"),
    ({"min_samples": 300}, "controller.response.min_samples"),
])
def test_inconsistent_settings_are_refused_in_one_line(overrides: dict, key: str) -> None:
    cfg = run_config("controller.response.enabled=true")
    for k, v in overrides.items():
        setattr(cfg.controller.response, k, v)
    with pytest.raises(ConfigError, match=key) as err:
        validate_controller(cfg.controller)
    assert "\n" not in str(err.value)


def test_the_servo_and_the_response_map_are_not_combined() -> None:
    with pytest.raises(ConfigError, match="choose one") as err:
        run_config("controller.response.enabled=true", "controller.servo.enabled=true")
    assert "\n" not in str(err.value)


@pytest.mark.slow
def test_a_heterogeneous_cable_runs_away_without_it_and_converges_with_it(tmp_path) -> None:
    """The robustness battery's heterogeneous steel cable, seed 1594 (measured, docs/robustness.md): the
    model's map runs away from its best (tests/test_oracle_jacobian.py cuts it at 12 s, past 120 mm);
    with the map from the loop's own motion it converges below 1 mm, and the trace records the window,
    τ (null before its first fit) and the dither every cycle."""
    _, model = run_trial(tmp_path / "model", *HETEROGENEOUS, "task=biarm", "seed=1594", "task.timeout_s=12")
    rows = [json.loads(line) for line in (tmp_path / "model" / "trace.jsonl").read_text().splitlines()]
    assert model.status == "not_converged" and model.final_mean_error_mm > min(r["mean_error_mm"] for r in rows) + 10.0
    _, learned = run_trial(tmp_path / "response", *HETEROGENEOUS, "task=biarm", "seed=1594", "controller.response.enabled=true")
    assert learned.status == "converged" and learned.final_mean_error_mm < 1.0, learned
    rows = [json.loads(line) for line in (tmp_path / "response" / "trace.jsonl").read_text().splitlines()]
    stepped = [r["response"] for r in rows if r["updated"] and r["response"]]
    assert len(stepped) > 0.9 * len(rows) and max(r["tau"] or 0.0 for r in stepped) > 0.05  # it saw the model's error
    assert all(0.2 - 1e-9 <= r["dither_mm"] <= 2.0 + 1e-9 for r in stepped)
