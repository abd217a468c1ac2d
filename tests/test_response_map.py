"""controller.response (dloctl.control.response): the object's map fitted over a window of the loop's
own measured motion, the model's map its prior, a dither for excitation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from loop_helpers import run_config, run_trial

from dloctl.config import ResponseConfig, validate_controller
from dloctl.contracts import Pose
from dloctl.control.response import TAU_MAX, ResponseMap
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
           drift: np.ndarray | None = None, walk: float = 0.0) -> list[np.ndarray | None]:
    """Closes a loop around the plant y = y0 + J_true u + noise: the grippers follow the (dithered)
    targets exactly — the loop's own motion standing in as a random walk of ``walk`` [m per cycle and
    axis; rad: the same number] about a fixed pose, or a steady ``drift`` [per cycle]; returns the fits."""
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
        move = drift if drift is not None else (rng.normal(0.0, walk, 12) - 0.05 * u if walk > 0 else None)
        targets = poses if move is None else [Pose(g.p + move[6 * i:6 * i + 3], exp_so3(move[6 * i + 3:6 * i + 6]) @ g.R)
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
    """Reference: the plant's own J_true. The model's map is 100 % off (scaled Frobenius); the grippers
    move as a loop moves them (a random walk of 1 mm / 1 mrad per cycle and axis about a pose, no dither);
    with 0.2 mm marker noise the fit after 200 cycles is within 10 % of J_true, and the window shows the
    model's error (τ far above the gate: the learned map has all the weight)."""
    J_true, J_model = _plant()
    assert _scaled_error(J_model, J_true) > 0.8
    rm = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    fits = _drive(rm, J_true, J_model, 200, noise=2e-4, walk=1e-3)
    assert fits[rm.c.min_samples - 2] is None and fits[-1] is not None  # no fit before min_samples readings
    assert _scaled_error(fits[-1], J_true) < 0.1, _scaled_error(fits[-1], J_true)
    assert rm.tau > 2 * rm.c.gate and rm.weight == 1.0
    assert rm.status()["samples"] == 200 and rm.status()["dither_mm"] == 0.0


def test_a_right_model_keeps_its_own_jacobian() -> None:
    """Where the model's map predicts the window's motion to within the noise, τ stays at its floor,
    below the gate: no learned map (the shape step uses the model's Jacobian unchanged). Without the
    gate the fit is still the model's to 2 %, and a plain least squares on the same data is worse."""
    J_true, _ = _plant()
    rm = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    fits = _drive(rm, J_true, J_true, 200, noise=2e-4, walk=1e-3)
    assert rm.tau == pytest.approx(rm.c.tau_min) and rm.weight == 0.0 and fits[-1] is None
    ungated = ResponseMap(ResponseConfig(enabled=True, gate=0.0), arms=2, n_markers=4, length=L)
    fits = _drive(ungated, J_true, J_true, 200, noise=2e-4, walk=1e-3)
    assert _scaled_error(fits[-1], J_true) < 0.02, _scaled_error(fits[-1], J_true)
    plain = ResponseMap(ResponseConfig(enabled=True, gate=0.0, tau_min=100.0), arms=2, n_markers=4, length=L)
    fits_plain = _drive(plain, J_true, J_true, 200, noise=2e-4, walk=1e-3)
    assert _scaled_error(fits_plain[-1], J_true) > 1.5 * _scaled_error(fits[-1], J_true)  # measured 1.8x


def test_the_window_drops_readings_far_from_the_current_pose() -> None:
    """window_m: a reading more than 20 mm from the current gripper pose is dropped (a secant over a
    long path is no local map). Moving 1 mm per cycle, the readings 0, 1, ..., 20 mm back are within
    reach (the one at 20 mm to rounding); with min_samples 5 the window rule alone decides."""
    J_true, J_model = _plant()
    rm = ResponseMap(ResponseConfig(enabled=True, min_samples=5), arms=2, n_markers=4, length=L)
    drift = np.zeros(12)
    drift[0] = 1e-3  # 1 mm per cycle along x for the s = 0 gripper
    _drive(rm, J_true, J_model, 100, noise=2e-4, drift=drift)
    assert 20 <= rm.samples <= 21, rm.samples
    floor = ResponseMap(ResponseConfig(enabled=True, min_samples=30), arms=2, n_markers=4, length=L)
    _drive(floor, J_true, J_model, 100, noise=2e-4, drift=drift)
    assert floor.samples == 30  # min_samples are kept however far
    still = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    _drive(still, J_true, J_model, 300, noise=2e-4)
    assert still.samples == still.c.window  # standing still: the window fills to its cap


def _direct_fit(rm: ResponseMap, J_model: np.ndarray) -> tuple[float, np.ndarray]:
    """τ and the ungated ridge map straight from the window's readings (centred, scaled), the module
    docstring's formulas without the running moments: the reference the moments must reproduce."""
    Z = rm._Z[(rm._first + np.arange(rm.samples)) % rm._Z.shape[0]]  # the window's readings [u, y], oldest first
    U = (Z[:, :rm.n_u] - Z[:, :rm.n_u].mean(axis=0)) / rm.su
    Y = (Z[:, rm.n_u:] - Z[:, rm.n_u:].mean(axis=0)) / rm.length
    Jp = J_model * (rm.su / rm.length)
    sig2 = (rm.c.noise_m / rm.length) ** 2
    R = Y - U @ Jp.T
    tau2 = max(float(np.sum(R * R)) - (rm.samples - 1) * rm.n_y * sig2, 0.0) / (float(np.sum(U * U)) * rm.n_y)
    tau2 = min(max(tau2, rm.c.tau_min ** 2), TAU_MAX ** 2)
    lam = sig2 / tau2
    J_s = np.linalg.solve(U.T @ U + lam * np.eye(rm.n_u), U.T @ Y + lam * Jp.T).T
    return float(np.sqrt(tau2)), J_s * (rm.length / rm.su)


def test_the_running_moments_reproduce_the_windows_direct_fit() -> None:
    """The fit reads the window through running sums (each reading added once, subtracted when it
    leaves, rebuilt every ``window`` readings): after 1000 cycles of a drifting random walk (readings
    dropped by distance and by the cap, four rebuilds) τ and the map equal the direct computation over
    the window's readings to round-off (measured: τ to 1e-14 relative, the map's entries to 5e-12 of
    its largest; asserted 1e-11 and 1e-9: the sums' round-off grows with the readings added and dropped)."""
    J_true, J_model = _plant()
    rm = ResponseMap(ResponseConfig(enabled=True, gate=0.0, window=150), arms=2, n_markers=4, length=L)
    rng = np.random.default_rng(7)
    poses = [Pose(np.array([0.0, 0.0, 0.5]), np.eye(3)), Pose(np.array([0.6, 0.0, 0.5]), np.eye(3))]
    checked, sizes = 0, set()
    y, step = rng.normal(0.0, 0.1, 12), np.zeros(12)
    for k in range(1000):
        if k > 0:
            y = y + J_true @ step + rng.normal(0.0, 2e-4, 12)
        rm.observe(poses, y.reshape(4, 3), seq=k)
        J_fit = rm.fit(J_model)
        if k >= 200:
            sizes.add(rm.samples)
        if k % 97 == 96:
            tau, J_ref = _direct_fit(rm, J_model)
            assert rm.tau == pytest.approx(tau, rel=1e-11)
            assert J_fit is not None and np.abs(J_fit - J_ref).max() <= 1e-9 * np.abs(J_ref).max()
            checked += 1
        step = rng.normal(0.0, 5e-4, 12) + (np.array([3e-4] + [0.0] * 11) if (k // 250) % 2 else 0.0)
        poses = [Pose(g.p + step[6 * i:6 * i + 3], exp_so3(step[6 * i + 3:6 * i + 6]) @ g.R) for i, g in enumerate(poses)]
    assert checked == 10 and min(sizes) < 100 and max(sizes) == 150  # the window shrank by distance and filled to its cap


def test_a_frame_seen_before_is_not_a_new_reading() -> None:
    """A camera slower than the loop hands the same frame (same seq) to several cycles while the grippers
    move on: those repeats are not readings (paired with moved grippers they would read as an object that
    does not follow)."""
    rm = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L)
    poses = [Pose(np.zeros(3), np.eye(3)), Pose(np.ones(3), np.eye(3))]
    y = np.zeros((4, 3))
    for k in range(30):
        moved = [Pose(g.p + 1e-3 * k, g.R) for g in poses]
        rm.observe(moved, y, seq=k // 3)  # each frame seen by three cycles
    assert rm.samples == 10
    rm.observe(poses, y)  # no frame number (a caller that has none): always a reading
    assert rm.samples == 11


def test_the_dither_is_bounded_smooth_within_its_share_of_the_acceleration_limits_and_reproducible() -> None:
    """The dither's offset stays within ±a per axis (±1.5 a rad/m about them), the increments it adds
    sum to that offset, and its target speed per arm stays within dither_share × a_max / K (eq. (3)
    then changes the commanded velocity by at most that share of the supervisor's acceleration limit per
    cycle); the same seed gives the same sequence; dither_ratio = 0 adds nothing."""
    c = ResponseConfig(enabled=True, dither_ratio=0.05)
    kw = {"dt_s": 0.01, "gains": (20.0, 20.0), "accel_limits": (1.0, 6.0)}
    rm = ResponseMap(c, arms=2, n_markers=4, length=L, **kw)
    poses = [Pose(np.zeros(3), np.eye(3)), Pose(np.ones(3), np.eye(3))]
    total, last = np.zeros(12), np.zeros(12)
    speeds = []
    for mean_mm in (500.0, 20.0, 0.5, float("nan")):
        for _ in range(300):
            out = rm.dithered(poses, mean_mm)
            total[:3] += out[0].p - poses[0].p
            total[6:9] += out[1].p - poses[1].p
            np.testing.assert_allclose(total[[0, 1, 2, 6, 7, 8]], rm._offset[[0, 1, 2, 6, 7, 8]], atol=1e-12)
            assert np.all(np.abs(rm._offset[[0, 1, 2, 6, 7, 8]]) <= c.dither_max_m + 1e-15)
            assert np.all(np.abs(rm._offset[[3, 4, 5, 9, 10, 11]]) <= c.dither_rad_per_m * c.dither_max_m + 1e-15)
            d = (rm._offset - last) / 0.01
            speeds.append((max(np.linalg.norm(d[:3]), np.linalg.norm(d[6:9])), max(np.linalg.norm(d[3:6]), np.linalg.norm(d[9:]))))
            last = rm._offset.copy()
        a = c.dither_min_m if mean_mm != mean_mm else min(c.dither_max_m, max(c.dither_min_m, c.dither_ratio * mean_mm * 1e-3))
        assert rm.dither_m == pytest.approx(a)
    v, w = np.max(speeds, axis=0)
    assert 0.5 * c.dither_share * 1.0 / 20.0 < v <= c.dither_share * 1.0 / 20.0 + 1e-12  # translation budget, and used
    assert w <= c.dither_share * 6.0 / 20.0 + 1e-12
    first = [p.p for p in ResponseMap(c, arms=2, n_markers=4, length=L, **kw).dithered(poses, 20.0)]
    again = ResponseMap(c, arms=2, n_markers=4, length=L, **kw).dithered(poses, 20.0)
    assert all(np.array_equal(a, b.p) for a, b in zip(first, again, strict=True))  # seeded
    off = ResponseMap(ResponseConfig(enabled=True), arms=2, n_markers=4, length=L, **kw)
    for _ in range(10):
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
    """On by default; the servo (which replaces the same map) is refused until it is switched off, in one
    line naming the key; the paper's preset has neither."""
    assert run_config().controller.response.enabled
    with pytest.raises(ConfigError, match="controller.response.enabled=false") as err:
        run_config("controller.servo.enabled=true")
    assert "\n" not in str(err.value)
    assert run_config("controller.servo.enabled=true", "controller.response.enabled=false").controller.servo.enabled
    assert not run_config("preset=paper").controller.response.enabled


@pytest.mark.slow
def test_a_heterogeneous_cable_runs_away_without_it_and_converges_with_it(tmp_path) -> None:
    """The robustness battery's heterogeneous steel cable, seed 1594 (measured, docs/robustness.md): the
    model's map runs away from its best (tests/test_oracle_jacobian.py cuts it at 12 s, past 120 mm);
    with the map from the loop's own motion it converges below 1 mm, and the trace records the window,
    τ (null before its first fit), the learned map's weight and the dither (none by default) every cycle."""
    _, model = run_trial(tmp_path / "model", *HETEROGENEOUS, "task=biarm", "seed=1594", "task.timeout_s=12",
                         "controller.response.enabled=false")
    rows = [json.loads(line) for line in (tmp_path / "model" / "trace.jsonl").read_text().splitlines()]
    assert model.status == "not_converged" and model.final_mean_error_mm > min(r["mean_error_mm"] for r in rows) + 10.0
    _, learned = run_trial(tmp_path / "response", *HETEROGENEOUS, "task=biarm", "seed=1594")  # the default
    assert learned.status == "converged" and learned.final_mean_error_mm < 1.0, learned
    assert 0 < learned.response_cycles < learned.iterations  # the summary counts the steps on the learned map
    rows = [json.loads(line) for line in (tmp_path / "response" / "trace.jsonl").read_text().splitlines()]
    stepped = [r["response"] for r in rows if r["updated"] and r["response"]]
    assert len(stepped) > 0.9 * len(rows) and max(r["tau"] or 0.0 for r in stepped) > 0.05  # it saw the model's error
    weights = [r["weight"] for r in stepped]
    assert 0.0 in weights and 1.0 in weights  # the model's Jacobian where it predicted, the learned map where not
    assert all(r["dither_mm"] == 0.0 for r in stepped)
