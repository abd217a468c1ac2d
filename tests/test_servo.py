"""The measured-response servo (dloctl.control.servo) on plants whose true Jacobian is known.

Reference values: the plants are y = y0 + A u(grippers) with A chosen here (u: the grippers'
displacement from a reference, dloctl.control.servo.displacement), so the Jacobian the probes must
measure is exactly A; nothing is taken from the rod model. The "arms" reach each target within the
cycle (the servo's logic does not depend on how fast they get there: it measures where they are).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dloctl.config import ControllerConfig, ServoConfig, ServoLaw, validate_controller
from dloctl.contracts import Pose
from dloctl.control.servo import MODEL, PROBE, SERVO, MeasuredServo, displacement, moved
from dloctl.errors import ConfigError

L = 0.8  # object length [m]
DT = 0.01  # cycle [s]


def _plant(seed: int, arms: int = 2, n_c: int = 4) -> tuple[np.ndarray, list[Pose], np.ndarray]:
    """A (3 n_c, 6 arms) in physical units (markers [m] per gripper m / rad), the reference poses, y0."""
    rng = np.random.default_rng(seed)
    su = np.tile([1.0, 1.0, 1.0, L, L, L], arms)  # a marker moves ~ as far as a gripper, or L per rad
    A = rng.normal(size=(3 * n_c, 6 * arms)) * su / 3.0
    ref = [Pose(rng.normal(size=3) * 0.3, np.eye(3)) for _ in range(arms)]
    y0 = rng.normal(size=3 * n_c) * 0.1
    return A, ref, y0


def _markers(A: np.ndarray, ref: list[Pose], y0: np.ndarray, grippers: list[Pose], noise: float, rng) -> np.ndarray:
    y = y0 + A @ displacement(grippers, ref)
    return (y + rng.normal(size=y.shape) * noise).reshape(-1, 3)


def _run(servo: MeasuredServo, A, ref, y0, target_u: np.ndarray, cycles: int, noise: float = 0.0,
         gain: float = 0.05, seed: int = 0):
    """Close the loop for ``cycles``: the model law (servo returns None) does not move the arms at all
    (a model whose step makes no progress); the servo's targets are reached at once. Returns the mean
    marker errors [mm] per cycle and the modes."""
    rng = np.random.default_rng(seed)
    target = (y0 + A @ target_u).reshape(-1, 3)
    grippers = list(ref)
    errors, modes = [], []
    for k in range(cycles):
        markers = _markers(A, ref, y0, grippers, noise, rng)
        eps = (target - markers).reshape(-1)
        mean_mm = float(np.linalg.norm(target - markers, axis=1).mean() * 1e3)
        errors.append(mean_mm)
        out = servo.targets(k * DT, mean_mm, grippers, markers, eps, gain)
        modes.append(servo.mode)
        if out is not None:
            grippers = out
    return errors, modes


def test_probes_measure_the_true_jacobian_and_the_servo_converges() -> None:
    """A stalled model law below engage_mm: after window_s the servo probes, fits J_u = A exactly
    (noise-free, a linear plant: least squares on 25 poses of 12 unknowns per row), then converges."""
    A, ref, y0 = _plant(1)
    cfg = ServoConfig(law=ServoLaw.gripper, enabled=True)
    servo = MeasuredServo(cfg, 2, 4, L)
    target_u = np.r_[0.004, -0.003, 0.002, 0.01, -0.02, 0.0, -0.002, 0.001, 0.003, 0.0, 0.01, 0.02]
    errors, modes = _run(servo, A, ref, y0, target_u, 2000)
    assert modes[0] == MODEL and PROBE in modes and modes[-1] == SERVO
    first_probe = modes.index(PROBE)
    assert first_probe * DT == pytest.approx(cfg.window_s, abs=2 * DT)  # no progress for window_s, then probing
    assert servo.J is not None
    assert servo.probes == 1
    assert errors[-1] < 1e-3 * errors[first_probe]  # the measured map takes it to the target
    # the Broyden updates keep J exact on an exactly linear plant (to the nonlinearity of rotations)
    assert np.linalg.norm(servo.J - A) / np.linalg.norm(A) < 0.05


def test_the_fit_is_exact_on_the_probe_poses() -> None:
    """The probe fit alone (no Broyden update yet): J_u equals A to rounding on a linear plant."""
    A, ref, y0 = _plant(2)
    servo = MeasuredServo(ServoConfig(law=ServoLaw.gripper, enabled=True, update_m=1.0), 2, 4, L)  # Broyden never updates
    _run(servo, A, ref, y0, np.full(12, 0.003), 400)
    assert servo.mode == SERVO and servo.updates == 0
    assert np.allclose(servo.J, A, rtol=0, atol=1e-9 * np.abs(A).max())


def test_an_object_that_drifts_while_probed_gives_its_drift_to_the_time_column_not_to_the_jacobian() -> None:
    """A plant that changes by itself at a constant rate while it is probed, y = y0 + A u + v t (a slip or
    creep: v = 5 mm/s per marker, the slip case's 15 mm over its first seconds): the fit's time column
    takes v (reported as drift_mm_s), J_u is still A to rounding. Without the time column the same
    samples give a map off by the drift read as response (v Δt / 2δ per ± pair), checked here too."""
    A, ref, y0 = _plant(2)
    rng = np.random.default_rng(7)
    v = rng.normal(size=A.shape[0])
    v *= 0.005 / np.sqrt(sum(float(v[3 * j:3 * j + 3] @ v[3 * j:3 * j + 3]) for j in range(4)) / 4)  # rms over the 4 markers' speeds: 5 mm/s
    def probe(max_drift_mm_s: float) -> tuple[MeasuredServo, list[str]]:
        servo = MeasuredServo(ServoConfig(law=ServoLaw.gripper, enabled=True, update_m=1.0, max_drift_mm_s=max_drift_mm_s), 2, 4, L)
        grippers, events = list(ref), []
        for k in range(400):
            t = k * DT
            markers = (y0 + A @ displacement(grippers, ref) + v * t).reshape(-1, 3)
            out = servo.targets(t, 5.0, grippers, markers, np.zeros(12), 0.05)  # 5 mm, stalled
            events.append(servo.event)
            if out is not None:
                grippers = out
            if servo.probes and servo.mode != PROBE:
                break
        return servo, events

    # the default bound (1 mm/s): an object changing this fast by itself loses its map at once
    servo, events = probe(1.0)
    assert servo.mode == MODEL and servo.J is None and servo.handbacks == 1
    assert servo.drift_mm_s == pytest.approx(5.0, rel=1e-6)
    assert any("drifted 5.00 mm/s" in e and "map discarded" in e for e in events)
    servo, _ = probe(10.0)  # allowed: the map is measured, the drift apart
    assert servo.mode == SERVO and servo.J is not None
    assert np.allclose(servo.J, A, rtol=0, atol=1e-9 * np.abs(A).max())
    assert servo.drift_mm_s == pytest.approx(5.0, rel=1e-6)
    U = np.array([q[0] for q in servo._samples])
    Y = np.array([q[1] for q in servo._samples])
    sol, *_ = np.linalg.lstsq((U - U.mean(0)) / servo.su, Y - Y.mean(0), rcond=None)
    off = np.linalg.norm(sol.T / servo.su - A) / np.linalg.norm(A)
    assert off > 0.05, off  # what the time column removes


@pytest.mark.parametrize(("arms", "returns"), [(2, [8, 17, 26]), (1, [8, 13])])
def test_the_probe_plan_returns_to_u0_after_every_eight_poses(arms: int, returns: list[int]) -> None:
    """The plan: each of the 6 x arms coordinates +δ then −δ (a pair never split), back at u0 (a zero
    entry, a sample for the time column) after every 8 probe poses and at the end."""
    servo = MeasuredServo(ServoConfig(law=ServoLaw.gripper, enabled=True), arms, 4 if arms == 2 else 3, L)
    g = [Pose(np.zeros(3), np.eye(3))] * arms
    servo._start_probe(g, np.zeros(servo.n_y), 5.0)
    zero = [k for k, d in enumerate(servo._plan) if not np.any(d)]
    assert zero == returns and zero[-1] == len(servo._plan) - 1
    moves = [d for d in servo._plan if np.any(d)]
    assert len(moves) == 12 * arms
    for i in range(6 * arms):
        assert np.array_equal(moves[2 * i], -moves[2 * i + 1]) and np.flatnonzero(moves[2 * i]).tolist() == [i]


def test_probing_under_marker_noise_gives_a_jacobian_that_points_the_right_way() -> None:
    """0.2 mm marker noise (the batteries'): the measured map is within 30 % of A, and the servo brings
    an error of a few mm below 1 mm."""
    A, ref, y0 = _plant(3)
    servo = MeasuredServo(ServoConfig(law=ServoLaw.gripper, enabled=True, update_m=1.0), 2, 4, L)
    target_u = np.r_[0.004, -0.003, 0.002, 0.01, -0.02, 0.0, -0.002, 0.001, 0.003, 0.0, 0.01, 0.02]
    errors, modes = _run(servo, A, ref, y0, target_u, 1500, noise=2e-4)
    assert SERVO in modes
    rel = np.linalg.norm(servo.J - A) / np.linalg.norm(A)
    assert rel < 0.3, rel
    assert np.mean(errors[-50:]) < 1.0


def test_a_law_that_makes_progress_never_probes() -> None:
    """An error halving every 0.2 s (slower than the model law's converging trials) never stalls."""
    servo = MeasuredServo(ServoConfig(law=ServoLaw.gripper, enabled=True), 2, 4, L)
    g = [Pose(np.zeros(3), np.eye(3))] * 2
    for k in range(1000):
        mean = 20.0 * 0.5 ** (k * DT / 0.2)
        assert servo.targets(k * DT, mean, g, np.zeros((4, 3)), np.zeros(12), 0.05) is None
    assert servo.mode == MODEL and servo.probes == 0


def test_no_probing_above_engage_mm_and_back_to_the_model_above_leave_mm() -> None:
    cfg = ServoConfig(law=ServoLaw.gripper, enabled=True, engage_mm=10.0, leave_mm=40.0)
    servo = MeasuredServo(cfg, 2, 4, L)
    g = [Pose(np.zeros(3), np.eye(3))] * 2
    for k in range(500):  # stalled at 15 mm: above engage_mm
        assert servo.targets(k * DT, 15.0, g, np.zeros((4, 3)), np.zeros(12), 0.05) is None
    assert servo.probes == 0
    A, ref, y0 = _plant(4)
    servo = MeasuredServo(cfg, 2, 4, L)
    _run(servo, A, ref, y0, np.full(12, 0.002), 400)
    assert servo.mode == SERVO
    out = servo.targets(10.0, 45.0, ref, np.zeros((4, 3)), np.zeros(12), 0.05)
    assert out is None and servo.mode == MODEL and "back to the model" in servo.event and servo.J is None


def test_a_probe_that_snaps_the_object_is_abandoned() -> None:
    """A mean error above leave_mm while probing (a probe pushed the object across a fold): the probe
    stops, nothing is fitted, the model's law drives again."""
    A, ref, y0 = _plant(4)
    servo = MeasuredServo(ServoConfig(enabled=True), 2, 4, L)
    _, modes = _run(servo, A, ref, y0, np.full(12, 0.002), 120)
    assert servo.mode == PROBE
    assert servo.targets(1.3, 100.0, ref, np.zeros((4, 3)), np.zeros(12), 0.05) is None
    assert servo.mode == MODEL and servo.J is None and "while probing" in servo.event


def test_no_probe_next_to_a_fold() -> None:
    """The model's fold margin below min_fold_margin (or unknown): a stalled law is left to itself."""
    servo = MeasuredServo(ServoConfig(enabled=True), 2, 4, L)
    g = [Pose(np.zeros(3), np.eye(3))] * 2
    for k in range(300):
        h = 0.002 if k < 200 else math.nan
        assert servo.targets(k * DT, 5.0, g, np.zeros((4, 3)), np.zeros(12), 0.05, fold_h=h) is None
    assert servo.probes == 0
    assert servo.targets(3.0, 5.0, g, np.zeros((4, 3)), np.zeros(12), 0.05, fold_h=0.02) is not None
    assert servo.mode == PROBE


def test_a_jump_between_cycles_is_not_learned() -> None:
    """A gripper displacement 10 x update_m since the last anchor (a hold, a retreat): re-anchored, no update."""
    A, ref, y0 = _plant(11)
    servo = MeasuredServo(ServoConfig(enabled=True, law=ServoLaw.gripper), 2, 4, L)
    _run(servo, A, ref, y0, np.full(12, 0.002), 400)
    assert servo.mode == SERVO
    J, n = servo.J.copy(), servo.updates
    far = moved(ref, np.r_[0.05, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    servo._anchor = (list(ref), (y0 + A @ displacement(ref, ref)))
    servo._broyden(far, np.zeros(12))  # markers inconsistent with A: would corrupt J if learned
    assert servo.updates == n and np.array_equal(servo.J, J)


def test_the_step_stays_inside_its_per_cycle_limits() -> None:
    A, ref, y0 = _plant(5)
    cfg = ServoConfig(law=ServoLaw.gripper, enabled=True, step_m=0.001, step_rad=0.01)
    servo = MeasuredServo(cfg, 2, 4, L)
    _run(servo, A, ref, y0, np.full(12, 0.002), 400)
    assert servo.mode == SERVO
    markers = _markers(A, ref, y0, ref, 0.0, np.random.default_rng(0))
    far = np.full(12, 0.5)  # a 0.5 m error: the step must still be within the limits
    out = servo.targets(4.0, 1e-6, ref, markers, far, 1.0)  # (an error that counts as progress: no new probe)
    du = displacement(out, ref)
    for i in range(2):
        assert np.linalg.norm(du[6 * i:6 * i + 3]) <= 0.001 + 1e-12
        assert np.linalg.norm(du[6 * i + 3:6 * i + 6]) <= 0.01 + 1e-12


def test_displacement_and_moved_are_inverse() -> None:
    rng = np.random.default_rng(6)
    ref = [Pose(rng.normal(size=3), np.eye(3)), Pose(rng.normal(size=3), np.eye(3))]
    d = rng.normal(size=12) * 0.1
    assert np.allclose(displacement(moved(ref, d), ref), d, atol=1e-12)


def test_one_arm() -> None:
    """One arm (6 gripper coordinates, three markers)."""
    A, ref, y0 = _plant(7, arms=1, n_c=3)
    servo = MeasuredServo(ServoConfig(law=ServoLaw.gripper, enabled=True), 1, 3, L)
    errors, modes = _run(servo, A, ref, y0, np.r_[0.003, -0.002, 0.001, 0.01, 0.0, -0.01], 1500)
    assert servo.mode == SERVO and errors[-1] < 1e-3 * max(errors)


def test_with_law_gamma_the_servo_hands_eq_2_the_measured_map_through_g() -> None:
    """law=gamma: in servo mode no targets of its own; measured_jacobian(G) = J_u G (the chain rule
    y = J_u u, u = G Γ0), None while the model's law or the probes drive."""
    A, ref, y0 = _plant(8)
    servo = MeasuredServo(ServoConfig(enabled=True, update_m=1.0), 2, 4, L)
    G = np.random.default_rng(8).normal(size=(12, 12))
    assert servo.measured_jacobian(G) is None
    _run(servo, A, ref, y0, np.full(12, 0.002), 400)
    assert servo.mode == SERVO
    assert servo.targets(4.0, 1e-6, ref, np.zeros((4, 3)), np.zeros(12), 0.05) is None
    assert np.allclose(servo.measured_jacobian(G), A @ G, atol=1e-9 * np.abs(A @ G).max())


def test_config_relations_are_checked() -> None:
    c = ControllerConfig()
    c.response.enabled = False  # the servo needs the response map off (tests/test_response_map.py)
    c.servo = ServoConfig(law=ServoLaw.gripper, enabled=True, engage_mm=50.0, leave_mm=40.0)
    with pytest.raises(ConfigError, match="controller.servo.engage_mm"):
        validate_controller(c)
    c.servo = ServoConfig(probe_m=-1.0)
    with pytest.raises(ConfigError, match="controller.servo.probe_m"):
        validate_controller(c)
    assert math.isfinite(ServoConfig().engage_mm)


def test_a_measured_map_that_agrees_with_the_model_hands_back_to_the_model() -> None:
    """After a probe: the model's map within agree_below of the measured one → the stall was not the
    Jacobian: model mode, and the next probe waits twice window_s; a wrong model's map keeps the servo."""
    A, ref, y0 = _plant(9)
    for J_model, mode in ((A * 1.1, MODEL), (-A, SERVO)):
        servo = MeasuredServo(ServoConfig(enabled=True), 2, 4, L)
        _run(servo, A, ref, y0, np.full(12, 0.002), 400)
        assert servo.mode == SERVO
        servo.compare(J_model)
        assert servo.mode == mode and "the model's map differs by" in servo.event
        if mode == MODEL:
            assert servo.handbacks == 1 and servo._progress.window_s == 2 * ServoConfig().window_s
            assert "back to the model's law" in servo.event
        else:
            assert servo.model_disagreement == pytest.approx(2.0)


def test_the_stability_monitor_reads_the_model_s_rigidity_while_the_law_steps_with_the_measured_map() -> None:
    """The measured map drops its noise directions (rank < 12), so J_u G has zero singular values: the
    stability monitor (sigma_min, the paper's) must read the model's force/moment block — the same
    number eq. (2) reports on the model's own Jacobian (the servo's first steps on the robustness
    battery stopped on 'sigma_min 1.5e-18' before)."""
    from dloctl.contracts import JacobianResult
    from dloctl.control.law import shape_step
    from dloctl.loop.step import ShapeStep

    rng = np.random.default_rng(10)
    J = rng.normal(size=(12, 12))
    scale = np.abs(rng.normal(size=12)) + 0.5
    jac = JacobianResult(J=J, points=np.zeros((4, 3)), scale=scale, mask=np.ones(12, bool),
                         end_pose=Pose(np.zeros(3), np.eye(3)), J_model=J)
    assert ShapeStep._model_sigma(jac) == pytest.approx(shape_step(jac, np.zeros(12), 0.05, 1e-3).sigma_min, rel=1e-12)


def test_on_the_simulated_rod_a_probe_measures_the_model_s_own_map_and_hands_back(tmp_path) -> None:
    """The shape step with the servo on a cable the model describes (the default x2 stiffness, which the
    fit learns): a probe forced early (min_progress 0.99: every window counts as a stall) measures the
    object's map; the model's map J_d G⁻¹ agrees with it (the layout of u in G and in the probes is the
    same), so the servo hands back to the model's law. The trace carries the modes, the summary the
    probing round; the arms never leave the supervisor's limits (the trial does not stop). Measured
    here: differs by 17 %, cosine 0.98."""
    import json

    from loop_helpers import run_trial

    _, s = run_trial(tmp_path, "object=steel_cable", "seed=5", "task.max_iterations=700", "controller.servo.enabled=true", "controller.response.enabled=false",
                     "controller.servo.min_progress=0.99", "controller.servo.max_probes=1", "controller.servo.engage_mm=5")
    rows = [json.loads(line) for line in (tmp_path / "trace.jsonl").read_text().splitlines()]
    modes = [r["servo"] for r in rows if r["servo"]]
    assert "probe" in modes and s.servo_probes == 1 and s.status in ("converged", "not_converged")
    events = [r["event"] for r in rows if "differs by" in (r["event"] or "")]
    assert len(events) == 1 and "back to the model's law" in events[0], events
    pct = float(events[0].split("differs by ")[1].split("%")[0])
    assert pct < 30.0
    after = modes[modes.index("probe"):]
    assert after[-1] == "model" and "servo" not in after  # handed back at once: never stepped with it
