"""The loop's parts, each alone (issue 25): the task set-up, the stop monitor, the hold and settle
policy, the record builder and the paused simulated clock.

The expected values are the parts' documented decisions (module docstrings of dloctl.loop.task, stop,
policy, record, progress); the trials are short seeded simulated ones (the loop helpers' config).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from loop_helpers import run_config

from dloctl.config import ControllerConfig, build_model
from dloctl.contracts import Frame, Pose
from dloctl.errors import ConfigError
from dloctl.loop import runner
from dloctl.loop.control import LoopControl
from dloctl.loop.policy import HOLD, RETREAT, TRACK, UPDATE, HoldPolicy
from dloctl.loop.progress import DivergenceGuard, LoopClock, ProgressMonitor
from dloctl.loop.record import build_record
from dloctl.loop.records import STATUS_CONVERGED, STATUS_INTERRUPTED, STATUS_NOT_CONVERGED, STATUS_SAFETY_STOP, read_trace
from dloctl.loop.runner import build_trial
from dloctl.loop.setup import simulated_task
from dloctl.loop.sinks import RunWriter
from dloctl.loop.state import Acted, LoopState, Sensed, StepResult
from dloctl.loop.stop import StopMonitor
from dloctl.loop.task import TrialTask, draw_target, set_up_task
from dloctl.rod.so3 import exp_so3

SHORT = ("object=rubber_band", "seed=3")


def _same_task(a: TrialTask, b: TrialTask) -> None:
    """Equal field by field (arrays and shapes exactly, bit for bit)."""
    assert np.array_equal(a.target, b.target)
    assert (a.target_shape is None) == (b.target_shape is None)
    if a.target_shape is not None:
        assert np.array_equal(a.target_shape.p, b.target_shape.p)
    assert len(a.target_poses) == len(b.target_poses)
    for p, q in zip(a.target_poses, b.target_poses, strict=True):
        assert np.array_equal(p.p, q.p) and np.array_equal(p.R, q.R)
    assert np.array_equal(a.initial_shape.p, b.initial_shape.p)
    assert a.approach_to == b.approach_to


# ---------------------------------------------------------------------------------------------- task set-up


def test_the_same_config_sets_up_an_equal_frozen_task_and_the_trial_uses_that_task() -> None:
    cfg = run_config(*SHORT)
    first, second = simulated_task(cfg), simulated_task(cfg)
    try:
        _same_task(first.task, second.task)
        assert first.task.target.shape == (3, 3) and first.task.target_shape is not None and len(first.task.target_poses) == 2
        with pytest.raises(dataclasses.FrozenInstanceError):
            first.task.target = np.zeros((3, 3))  # type: ignore[misc]
        with pytest.raises(ValueError, match="read-only"):
            first.task.target[0, 0] = 1.0
        # the runner's set-up draws the very same task (what the sweep's reference relies on)
        trial = build_trial(cfg, [])
        try:
            _same_task(trial.task, first.task)
        finally:
            trial._release_opened()
    finally:
        first.close()
        second.close()


def test_a_different_seed_draws_a_different_target() -> None:
    a, b = simulated_task(run_config(*SHORT)), simulated_task(run_config("object=rubber_band", "seed=4"))
    try:
        assert not np.array_equal(a.task.target, b.task.target)
    finally:
        a.close()
        b.close()


def test_on_hardware_the_task_touches_nothing_and_says_what_it_needs() -> None:
    cfg = run_config(*SHORT)
    marker_s = np.asarray(cfg.object.markers, dtype=float)
    model = build_model(cfg.object)
    pts = [[0.1 * i, 0.0, 0.3] for i in range(len(marker_s))]
    poses = [[0.0, 0.0, 0.3, 0.0, 0.0, 0.0], [0.3, 0.0, 0.3, 0.0, 0.0, 0.0]]
    task = dataclasses.replace(cfg.task, target="points", target_points=pts, initial="poses", initial_poses=poses)
    got = set_up_task(task, cfg.object.name, model, marker_s, np.random.default_rng(0), None, None)
    assert np.array_equal(got.target, np.asarray(pts)) and got.target_shape is None and got.target_poses == ()
    assert got.initial_shape is None and got.approach_to is not None and len(got.approach_to) == 2
    assert np.allclose(got.approach_to[1].p, [0.3, 0.0, 0.3])
    with pytest.raises(ConfigError, match="task.target=random needs a simulating robot"):
        set_up_task(dataclasses.replace(task, target="random"), cfg.object.name, model, marker_s, np.random.default_rng(0), None, None)
    with pytest.raises(ConfigError, match="task.initial=random needs a simulating robot"):
        set_up_task(dataclasses.replace(task, initial="random"), cfg.object.name, model, marker_s, np.random.default_rng(0), None, None)


def test_draw_target_lets_the_caller_refuse_a_draw() -> None:
    """The twin's reachability check: its error propagates; an accepting check sees the poses drawn."""
    setup = simulated_task(run_config(*SHORT))
    try:
        world, task = setup.context.world, run_config(*SHORT).task
        start = setup.robot.grippers()
        args = (world, task.workspace, setup.context.model.length, None, start, world.shape, world.markers(),
                world.marker_s, task.min_initial_error_mm)
        seen: list[Any] = []
        drawn = draw_target(world, np.random.default_rng(7), *args[1:], accept=seen.append)
        assert drawn is not None and len(seen) == 1 and seen[0] == list(drawn.poses)

        def refuse(poses: list[Pose]) -> None:
            raise ConfigError("out of reach")

        with pytest.raises(ConfigError, match="out of reach"):
            draw_target(world, np.random.default_rng(7), *args[1:], accept=refuse)
        assert draw_target(world, np.random.default_rng(7), *args[1:-1], 1e9) is None  # never far enough
    finally:
        setup.close()


# ---------------------------------------------------------------------------------------------- stop monitor


def _monitor(*overrides: str, control: LoopControl | None = None) -> StopMonitor:
    cfg = run_config(*SHORT, *overrides)
    return StopMonitor(cfg.task, cfg.controller, control or LoopControl(0.1, 0.01, 1.0, 0.01), runner.signal_count())


def test_the_stop_monitor_limits_count_active_cycles_and_time() -> None:
    m = _monitor("task.max_iterations=50", "task.timeout_s=2.0")
    assert m.limit(49, 1.99, 5.0).end is None
    it = m.limit(50, 0.5, 5.0)
    assert it.end is not None and (it.end.status, it.end.reason) == (STATUS_NOT_CONVERGED, "iteration limit 50 reached") and it.may_return
    out = m.limit(10, 2.01, 5.0)
    assert out.end is not None and out.end.reason == "timeout: 2.0 s elapsed with mean error 5.000 mm" and out.may_return


def test_the_stop_monitor_ends_on_requests_interrupt_first() -> None:
    control = LoopControl(0.1, 0.01, 1.0, 0.01)
    m = _monitor(control=control)
    assert m.requested() is None
    control.request_stop("operator said stop")
    end = m.requested()
    assert end is not None and (end.status, end.reason) == (STATUS_SAFETY_STOP, "operator said stop")
    control.request_interrupt("interrupted by a test")
    end = m.requested()
    assert end is not None and (end.status, end.reason) == (STATUS_INTERRUPTED, "interrupted by a test")


def test_the_stop_monitor_ends_on_a_safety_stop_only_when_there_is_one() -> None:
    end = StopMonitor.safety("workspace limit: arm 0 at z = -0.2 m")
    assert end is not None and (end.status, end.reason) == (STATUS_SAFETY_STOP, "workspace limit: arm 0 at z = -0.2 m")
    assert StopMonitor.safety("") is None


def test_the_stop_monitor_reacts_to_divergence_and_progress() -> None:
    dv = DivergenceGuard(5.0, 0.2, 0.0, 3, 1.0, 0.5, 0.3)
    m = _monitor()
    assert m.divergence("", dv, 10.0).end is None and not m.divergence("", dv, 10.0).event
    slow = m.divergence(DivergenceGuard.SLOW, dv, 10.0)
    assert slow.reestimate and slow.hold_s is None and slow.end is None and "divergence guard (slow)" in slow.event
    hold = m.divergence(DivergenceGuard.HOLD, dv, 10.0)
    assert hold.reestimate and hold.hold_s == pytest.approx(0.3) and "holding 0.3 s" in hold.event
    stop = m.divergence(DivergenceGuard.STOP, dv, 10.0)
    assert stop.end is not None and stop.end.status == STATUS_SAFETY_STOP and not stop.may_return
    assert "stood down" in m.divergence("recovered", dv, 10.0).event
    retreating = _monitor("controller.divergence.retreat=true")
    assert all(retreating.divergence(r, dv, 10.0).retreat for r in (DivergenceGuard.SLOW, DivergenceGuard.HOLD, DivergenceGuard.STOP))
    conv = m.progress(ProgressMonitor.CONVERGED, 0.5)
    assert conv.end is not None and conv.end.status == STATUS_CONVERGED and not conv.may_return
    stalled = m.progress(ProgressMonitor.STALLED, 12.345)
    assert stalled.end is not None and stalled.end.reason.startswith("stalled: mean error 12.35 mm") and stalled.may_return
    assert stalled.end.reason.endswith("(the target may be unattainable)")
    held = m.progress(ProgressMonitor.STALLED, 12.345, limited=("arm 1: joint 7 at the end of its range",))
    assert held.end is not None and held.end.reason.endswith("(the target may be unattainable; arm 1: joint 7 at the end of its range)")
    release = m.progress(ProgressMonitor.RELEASE, 3.0)
    assert release.release_guard and release.end is None and "fold guard released" in release.event
    assert m.progress("", 3.0).end is None and not m.progress("", 3.0).release_guard


def test_with_an_end_tolerance_convergence_waits_for_the_ends_or_their_stall() -> None:
    """The markers below tolerance for the window: without an end tolerance (NaN, the default: no
    null-space step) that is convergence; with one, the monitor waits while the grippers' distance to
    the target's end poses falls, converges once it is within, or once it has not fallen by
    stall_ratio for stall_s (flagged); the markers' own stall clock does not run meanwhile."""
    plain = ProgressMonitor(1.0, 3, 5.0, 0.02, 0.0)
    assert [plain.observe(0.5, 0.01 * k, False, 8.0) for k in range(3)] == ["", "", ProgressMonitor.CONVERGED]
    assert not plain.waiting_for_ends  # nothing to wait for: the markers' convergence ends the trial
    m = ProgressMonitor(1.0, 3, 5.0, 0.02, 0.0, end_tolerance_mm=2.0)
    t, verdicts = 0.0, []
    for ends in [8.0] * 3 + list(np.linspace(8.0, 2.5, 800)) + [1.9]:  # 8 s of the ends closing in, the markers at 0.5 mm
        verdicts.append(m.observe(0.5, t, False, ends))
        t += 0.01
    assert verdicts[:-1] == [""] * (len(verdicts) - 1) and verdicts[-1] == ProgressMonitor.CONVERGED
    assert not m.ends_stalled
    m = ProgressMonitor(1.0, 3, 5.0, 0.02, 0.0, end_tolerance_mm=2.0)
    verdicts = [m.observe(0.5, 0.01 * k, False, 6.0) for k in range(600)]  # ends stuck at 6 mm from t = 0
    first = verdicts.index(ProgressMonitor.CONVERGED)
    # the ends' clock starts when the markers have converged (cycle 2, t = 0.02 s): the first cycle more than stall_s later
    assert m.ends_stalled and first == next(k for k in range(600) if 0.01 * k - 0.01 * 2 > 5.0)
    # the markers hovering at the tolerance (one cycle above it every 2 s) do not hold the ends' stall clock back
    m = ProgressMonitor(1.0, 10, 5.0, 0.02, 0.0, end_tolerance_mm=2.0)
    verdicts = [m.observe(1.05 if k % 200 == 150 else 0.9, 0.01 * k, False, 6.0) for k in range(3000)]
    assert ProgressMonitor.CONVERGED in verdicts and m.ends_stalled
    # while the loop waits for the ends the markers' own stall clock does not run: leaving the tolerance
    # after 6 s of waiting is not a stall
    m = ProgressMonitor(1.0, 3, 5.0, 0.02, 0.0, end_tolerance_mm=2.0)
    t = 0.0
    for e in np.linspace(8.0, 2.5, 600):
        assert m.observe(0.5, t, False, float(e)) == ""
        t += 0.01
    assert m.waiting_for_ends
    assert m.observe(1.5, t, False, 2.4) == "" and not m.waiting_for_ends
    mon = _monitor()
    within = mon.progress(ProgressMonitor.CONVERGED, 0.5, 1.5, False).end
    assert within is not None and within.reason.endswith("and the ends within 2 mm of the target's end poses (1.50 mm)")
    stuck = mon.progress(ProgressMonitor.CONVERGED, 0.5, 6.0, True).end
    assert stuck is not None and stuck.status == STATUS_CONVERGED and "the ends 6.00 mm from the target's end poses" in stuck.reason
    assert mon.progress(ProgressMonitor.CONVERGED, 0.5).end.reason == "mean error below 1.0 mm for 10 iterations"  # type: ignore[union-attr]
    # a limit while the loop waits for the ends: converged (the markers are there), saying where the ends were
    late = mon.limit(10, 31.0, 0.6, True, 4.25).end
    assert late is not None and late.status == STATUS_CONVERGED and not mon.limit(10, 31.0, 0.6, True, 4.25).may_return
    assert late.reason.startswith("mean error below 1.0 mm for 10 iterations; the ends 4.25 mm from the target's end poses at the timeout")
    early = mon.limit(10, 31.0, 0.6).end
    assert early is not None and early.status == STATUS_NOT_CONVERGED


# ---------------------------------------------------------------------------------------------- hold policy


def _pose(x: float, angle: float = 0.0) -> Pose:
    return Pose(np.array([x, 0.0, 0.0]), exp_so3(np.array([0.0, 0.0, angle])))


def test_the_hold_policy_names_why_the_arms_hold() -> None:
    h = HoldPolicy.hold_reason
    assert h(True, False, 0.0, 10.0) == "paused"  # a pause first
    assert h(False, False, 0.0, 10.0) == "markers missing or NaN"
    assert h(False, True, 1.0, 2.0) == "divergence guard: holding before re-estimating"
    assert h(False, True, 2.0, 2.0) == ""
    assert HoldPolicy.error_hold("", False) == "non-finite marker error"
    assert HoldPolicy.error_hold("paused", False) == "paused" and HoldPolicy.error_hold("", True) == ""


def test_the_settle_gate_waits_for_the_arms_or_for_its_cycle_limit() -> None:
    c = dataclasses.replace(ControllerConfig(), settle_translation_m=1e-3, settle_rotation_rad=1e-2, settle_max_cycles=5)
    p = HoldPolicy(c)
    targets = [_pose(0.0), _pose(0.5)]
    assert p.settled([_pose(0.0005), _pose(0.5)], targets, 0)
    assert not p.settled([_pose(0.002), _pose(0.5)], targets, 0)  # 2 mm away
    assert not p.settled([_pose(0.0), _pose(0.5, 0.02)], targets, 0)  # 0.02 rad away
    assert p.settled([_pose(0.002), _pose(0.5)], targets, 5)  # tracked for settle_max_cycles
    assert p.settled([_pose(0.002)], [], 0)  # no targets yet
    ungated = HoldPolicy(dataclasses.replace(c, settle_translation_m=0.0, settle_rotation_rad=0.0))
    assert ungated.settled([_pose(1.0), _pose(2.0)], targets, 0)
    far = [_pose(0.002), _pose(0.5)]
    assert p.mode("paused", True, far, targets, 0, True) == HOLD
    assert p.mode("", True, far, targets, 0, True) == RETREAT
    assert p.mode("", False, far, targets, 0, True) == TRACK
    assert p.mode("", False, far, targets, 0, False) == UPDATE  # no estimate yet
    assert p.mode("", False, targets, targets, 0, True) == UPDATE


# ---------------------------------------------------------------------------------------------- record builder


def _record_inputs(held: str) -> tuple[LoopState, Sensed, Acted]:
    from dloctl.rod import Gamma0

    clock = LoopClock(True, 0.01, 0.0)
    st = LoopState(clock=clock, progress=None, cosines=None, guard=None, end_targets="tangent")  # type: ignore[arg-type]
    st.k, st.mean, st.maxe = 7, 4.0, 6.0
    st.gamma_hat = st.gamma_next = Gamma0(np.array([0.1, 0.0, 0.0]), np.eye(3), np.zeros(3), np.array([0.0, 0.0, 0.5]))
    st.targets_out = [_pose(0.1), _pose(0.6)]
    markers = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    frame = Frame(0.07, markers, seq=3, dropped=1, frame_number=42)
    seen = Sensed(0.07, 0.0, 0.001, frame, [_pose(0.0), _pose(0.5)], 0.02, "gain 0.1", 0.1, held == "paused", held,
                  False, np.array([4.0, 2.0]))
    step = StepResult(np.zeros((2, 3)), 0.002, fold_h=0.3, fold_active=True, fold_barrier=False)
    done = Acted(np.ones((2, 6)), step, {"perception": 1.0}, "gain 0.1", updated=not held, sigma_min=0.2, cosine=0.9,
                 sup_notes="", speed_scale=0.5, t_sent=123.0, wrenches=[[1.0] * 6])
    return st, seen, done


def test_the_record_builder_fills_every_field_from_the_cycle() -> None:
    st, seen, done = _record_inputs("")
    rec = build_record(st, seen, done, wall_s=1.5, simulated=True, world_shape=None, stiffness_scale=1.2,
                       jacobian_status={"trust": 1.0})
    assert (rec.iteration, rec.time_s, rec.wall_s, rec.mean_error_mm, rec.max_error_mm) == (7, 0.07, 1.5, 4.0, 6.0)
    assert rec.errors_mm == [4.0, 2.0] and rec.gamma_hat[:3] == [0.1, 0.0, 0.0] and rec.gamma_hat[-1] == 0.5
    assert rec.gamma_next == rec.gamma_hat and rec.targets[1][:3] == [0.6, 0.0, 0.0] and rec.grippers[0] == [0.0] * 6
    assert rec.gripper_rotations[0] == np.eye(3).reshape(-1).tolist() and rec.commands == np.ones((2, 6)).tolist()
    assert (rec.sigma_min, rec.cosine, rec.gain, rec.held, rec.hold_reason) == (0.2, 0.9, 0.1, False, "")
    assert (rec.frames_dropped, rec.frame_seq, rec.frame_number, rec.frame_age_s) == (1, 3, 42, 0.02)
    assert (rec.fold_margin, rec.fold_guarded, rec.fold_barrier, rec.speed_scale) == (0.3, True, False, 0.5)
    assert rec.stiffness_scale == 1.2 and rec.jacobian_status == {"trust": 1.0} and rec.wrenches == [[1.0] * 6]
    assert rec.true_shape == [] and rec.model_shape == [] and rec.updated and rec.event == "gain 0.1"
    assert math.isnan(rec.command_sent_s)  # a simulated clock's stamp is not wall time
    assert math.isnan(rec.period_s)  # set by the loop after the clock's wait
    wall = build_record(st, seen, done, wall_s=1.5, simulated=False, world_shape=None, stiffness_scale=1.2, jacobian_status={})
    assert wall.command_sent_s == 123.0


def test_a_held_record_has_no_next_estimate() -> None:
    st, seen, done = _record_inputs("paused")
    rec = build_record(st, seen, done, wall_s=0.0, simulated=True, world_shape=None, stiffness_scale=math.nan, jacobian_status={})
    assert rec.held and rec.hold_reason == "paused" and rec.gamma_next == [] and rec.gamma_hat != []


# ---------------------------------------------------------------------------------------------- a pause in simulation


def test_a_simulated_clock_paces_paused_cycles_at_dt_on_the_wall_clock() -> None:
    t = [0.0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        t[0] += s

    clock = LoopClock(True, 0.01, 0.0, wall=lambda: t[0], sleep=sleep)
    for _ in range(5):  # unpaused: as fast as it computes
        assert clock.wait(False) == 0.01
        clock.tick(False)
    assert slept == []
    for _ in range(4):  # paused, each cycle computing 1 ms: the wall paces them dt apart
        t[0] += 0.001
        clock.wait(True)
        clock.tick(True)
    assert slept == pytest.approx([0.009, 0.009, 0.009])  # the first paused cycle does not wait
    t[0] += 0.05  # a paused cycle that took longer than dt: no catch-up burst, the schedule restarts
    clock.wait(True)
    assert len(slept) == 3
    clock.wait(False)
    clock.wait(True)  # a new pause starts at once
    assert len(slept) == 3 and clock.now == pytest.approx(0.05)  # simulated time stood still while paused


class _SleepCounter(LoopClock):
    """The loop's clock, recording what it sleeps [s] (and sleeping it)."""

    sleeps: list[float] = []

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)

        def sleep(s: float) -> None:
            _SleepCounter.sleeps.append(s)
            time.sleep(s)

        self.sleep = sleep


def test_a_pause_in_simulation_writes_rows_at_the_control_rate_and_uses_up_no_iterations(tmp_path: Path, monkeypatch) -> None:
    """40 paused cycles against a 30-iteration limit: the trial still runs 30 unpaused iterations, the
    40 paused rows are marked and were paced (39 waits of at most dt_s on the wall clock)."""
    _SleepCounter.sleeps = []
    monkeypatch.setattr(runner, "LoopClock", _SleepCounter)
    cfg = run_config(*SHORT, "task.max_iterations=30", "task.timeout_s=100")
    cfg.run_dir = str(tmp_path)
    trial = build_trial(cfg, [RunWriter(tmp_path)])

    class Pause:
        def on_start(self, info: Any) -> None:
            pass

        def on_iteration(self, rec: Any) -> None:
            if rec.iteration in (9, 49):
                trial.control.toggle_pause()

        def on_end(self, summary: Any) -> None:
            pass

    trial.sinks.insert(0, Pause())
    summary = trial.run()
    rows = read_trace(str(tmp_path / "trace.jsonl"))
    paused = [r for r in rows if r["hold_reason"] == "paused"]
    assert len(paused) == 40 and all(r["held"] for r in paused)
    assert summary.reason == "iteration limit 30 reached" and summary.iterations == 30 + 40
    assert 0 < len(_SleepCounter.sleeps) <= 39 and all(0 < s <= cfg.controller.dt_s for s in _SleepCounter.sleeps)


def test_finite_markers_with_an_overflowing_error_hold_the_arms(tmp_path: Path) -> None:
    """Markers at 1e308 m are finite, their distance to the target is not: that cycle holds (policy's
    ``error_hold``) and commands nothing; the trial goes on."""
    cfg = run_config(*SHORT, "task.max_iterations=12", "task.timeout_s=100")
    cfg.run_dir = str(tmp_path)
    trial = build_trial(cfg, [RunWriter(tmp_path)])
    read, reads = trial.plugins.perception.read, [0]

    def overflowing(now: float) -> Frame:
        frame = read(now)
        reads[0] += 1
        return dataclasses.replace(frame, markers=np.full_like(frame.markers, 1e308)) if reads[0] == 6 else frame

    trial.plugins.perception.read = overflowing
    summary = trial.run()
    rows = read_trace(str(tmp_path / "trace.jsonl"))
    bad = [r for r in rows if r["hold_reason"] == "non-finite marker error"]
    assert len(bad) == 1 and bad[0]["held"] and bad[0]["iteration"] == 4 and np.allclose(bad[0]["commands"], 0.0)
    assert summary.reason == "iteration limit 12 reached" and summary.held_cycles == 1


def test_a_target_file_with_the_grippers_poses_gives_the_task_its_end_poses(tmp_path: Path) -> None:
    """A target captured with the grippers (``capture-target ... robot=NAME``) carries their poses: the
    task's target_poses are those (what controller.shape_gain and end_targets=absolute read); a
    markers-only file gives none."""
    import json

    from dloctl.rod.so3 import exp_so3
    from dloctl.targets import target_document

    cfg = run_config(*SHORT)
    marker_s = np.asarray(cfg.object.markers, dtype=float)
    model = build_model(cfg.object)
    pts = [[0.1 * i, 0.0, 0.3] for i in range(len(marker_s))]
    ends = [Pose(np.array([0.0, 0.0, 0.3]), exp_so3(np.array([0.0, 1.5, 0.0]))), Pose(np.array([0.5, 0.02, 0.3]), exp_so3(np.array([0.1, 1.6, 0.0])))]
    with_poses, markers_only = tmp_path / "t.json", tmp_path / "m.json"
    with_poses.write_text(json.dumps(target_document(cfg.object.name, marker_s.tolist(), pts, grippers=ends)))
    markers_only.write_text(json.dumps(target_document(cfg.object.name, marker_s.tolist(), pts)))
    task = dataclasses.replace(cfg.task, target="file", target_file=str(with_poses), initial="current")
    got = set_up_task(task, cfg.object.name, model, marker_s, np.random.default_rng(0), None, None)
    assert np.allclose(got.target, pts) and len(got.target_poses) == 2
    assert np.allclose(got.target_poses[1].p, ends[1].p) and np.allclose(got.target_poses[1].R, ends[1].R)
    plain = set_up_task(dataclasses.replace(task, target_file=str(markers_only)), cfg.object.name, model, marker_s,
                        np.random.default_rng(0), None, None)
    assert plain.target_poses == ()
    with pytest.raises(ConfigError, match="holds 2 gripper poses; the task has 1 arms"):
        set_up_task(dataclasses.replace(task, arms=1, base_pose=[0.0] * 6), cfg.object.name, model, marker_s, np.random.default_rng(0), None, None)
