"""Faults end a trial cleanly (issue 11): interrupts, a failing run directory, non-finite commands, and a
pause that must not count as time without progress.

Each test runs a short seeded simulated trial in-process (rubber band, the loop helpers' config) and
injects the fault through a sink, a wrapped plugin method or a replaced supervisor, then reads what the
trial returned and what its run directory holds.
"""

from __future__ import annotations

import copy
import errno
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from loop_helpers import run_config

from dloctl.control.fold import GuardResult
from dloctl.control.law import LawStep
from dloctl.control.safety import Supervisor, Verdict
from dloctl.loop import runner
from dloctl.loop import step as shape_stepping
from dloctl.loop.progress import LoopClock, ProgressMonitor
from dloctl.loop.records import STATUS_INTERRUPTED, read_trace
from dloctl.loop.rundir import RunWriteError
from dloctl.loop.runner import Trial, build_trial
from dloctl.loop.sinks import RunWriter

SHORT = ("object=rubber_band", "seed=3")


def _trial(run_dir: Path, *overrides: str, sinks: list[Any] | None = None, writer: RunWriter | None = None) -> Trial:
    cfg = run_config(*SHORT, *overrides)
    cfg.run_dir = str(run_dir)
    return build_trial(cfg, [*(sinks or []), writer or RunWriter(run_dir)])


def _on_disk(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))


class AtIteration:
    """A sink that calls ``action(record)`` on the records whose iteration is in ``at``."""

    def __init__(self, at: dict[int, Any]) -> None:
        self.at = at

    def on_start(self, info: dict[str, Any]) -> None:
        pass

    def on_iteration(self, record: Any) -> None:
        if record.iteration in self.at:
            self.at[record.iteration](record)

    def on_end(self, summary: Any) -> None:
        pass


def _spy_stop(trial: Trial, log: list[str]) -> None:
    robot = trial.plugins.robot
    stop = robot.stop

    def logged() -> None:
        log.append("stop")
        stop()

    robot.stop = logged


# ---------------------------------------------------------------------------------------------- interrupts


def _raise_interrupt(record: Any) -> None:
    raise KeyboardInterrupt


def test_an_interrupt_in_the_loop_stops_the_arms_and_ends_interrupted(tmp_path: Path) -> None:
    # the sink comes before the run writer: the interrupted cycle's record is not in the trace
    trial = _trial(tmp_path, "task.timeout_s=10", sinks=[AtIteration({12: _raise_interrupt})])
    summary = trial.run()  # returns, does not re-raise
    assert summary.status == STATUS_INTERRUPTED == "interrupted"
    assert summary.reason == "interrupted by SIGINT"  # no signal handler installed: a plain Ctrl-C
    assert trial.plugins.robot.stopped
    on_disk = _on_disk(tmp_path)
    assert on_disk["status"] == "interrupted" and on_disk["iterations"] == 12 == len(read_trace(str(tmp_path / "trace.jsonl")))
    assert math.isfinite(on_disk["final_mean_error_mm"]) and on_disk["traceback"] == ""
    shapes = json.loads((tmp_path / "shapes.json").read_text(encoding="utf-8"))
    assert shapes["final"] is not None and len(shapes["final_markers"]) == 3


def test_an_interrupt_inside_a_plugin_call_ends_interrupted(tmp_path: Path) -> None:
    trial = _trial(tmp_path, "task.timeout_s=10")
    robot = trial.plugins.robot
    command, calls = robot.command, []

    def interrupted_command(twists: np.ndarray, dt_s: float) -> None:
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        command(twists, dt_s)

    robot.command = interrupted_command
    summary = trial.run()
    assert summary.status == "interrupted" and summary.iterations == 4 and robot.stopped
    assert _on_disk(tmp_path)["status"] == "interrupted"


def test_a_second_interrupt_during_the_clean_up_does_not_lose_the_summary(tmp_path: Path) -> None:
    """Ctrl-C again while the arms are being stopped and again while summary.json is written: each
    step is restarted, the summary is on disk, the arms are stopped."""
    writer_calls: list[str] = []

    class Impatient(RunWriter):
        def on_end(self, summary: Any) -> None:
            writer_calls.append(summary.status)
            if len(writer_calls) == 1:
                raise KeyboardInterrupt
            super().on_end(summary)

    trial = _trial(tmp_path, "task.timeout_s=10", sinks=[AtIteration({6: _raise_interrupt})], writer=Impatient(tmp_path))
    robot = trial.plugins.robot
    stop, stops = robot.stop, []

    def impatient_stop() -> None:
        stops.append(1)
        if len(stops) == 1:
            raise KeyboardInterrupt
        stop()

    robot.stop = impatient_stop
    summary = trial.run()
    assert summary.status == "interrupted" and robot.stopped and len(stops) >= 2
    assert writer_calls == ["interrupted", "interrupted"] and _on_disk(tmp_path)["status"] == "interrupted"


def test_an_interrupt_request_from_the_ui_ends_interrupted(tmp_path: Path) -> None:
    trial = _trial(tmp_path, "task.timeout_s=10")
    trial.sinks.insert(0, AtIteration({3: lambda r: trial.control.request_interrupt("interrupted by ctrl+c in the terminal UI")}))
    summary = trial.run()
    assert (summary.status, summary.reason, summary.iterations) == ("interrupted", "interrupted by ctrl+c in the terminal UI", 4)
    assert trial.plugins.robot.stopped


# ---------------------------------------------------------------------------------------------- the run directory


class FullDisk(RunWriter):
    """The trace write fails at ``at`` (as the run writer reports a full disk); ``summary_fails``: the
    summary cannot be written either."""

    def __init__(self, run_dir: Path, log: list[str], at: int = 8, summary_fails: bool = False) -> None:
        super().__init__(run_dir)
        self.log, self.at, self.summary_fails = log, at, summary_fails

    def on_iteration(self, record: Any) -> None:
        if record.iteration == self.at:
            raise RunWriteError(f"cannot append to {self.trace_path}: No space left on device; the trace keeps its {self.at} complete lines")
        super().on_iteration(record)

    def on_end(self, summary: Any) -> None:
        self.log.append(f"summary {summary.status}")
        if self.summary_fails:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.run_dir / "summary.json"))
        super().on_end(summary)


def test_a_full_disk_stops_the_arms_then_ends_with_an_error_summary(tmp_path: Path) -> None:
    log: list[str] = []
    trial = _trial(tmp_path, "task.timeout_s=10", writer=FullDisk(tmp_path, log))
    _spy_stop(trial, log)
    summary = trial.run()
    assert summary.status == "error" and summary.traceback == ""
    assert "trace.jsonl" in summary.reason and "No space left on device" in summary.reason
    assert log.index("stop") < log.index("summary error")  # the arms first
    assert _on_disk(tmp_path)["reason"] == summary.reason and summary.iterations == 8
    assert not (tmp_path / "shapes.json").exists()  # the run dir failed: no further writes but the summary


def test_when_the_summary_cannot_be_written_either_one_line_on_stderr(tmp_path: Path, capsys) -> None:
    log: list[str] = []
    trial = _trial(tmp_path, "task.timeout_s=10", writer=FullDisk(tmp_path, log, summary_fails=True))
    summary = trial.run()
    assert summary.status == "error" and trial.plugins.robot.stopped
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dloctl: error: summary not written:") and "summary.json" in err[0]
    assert "No space left on device" in err[0] and not (tmp_path / "summary.json").exists()


def test_a_failed_shapes_write_at_the_end_makes_the_outcome_an_error(tmp_path: Path) -> None:
    class NoShapes(RunWriter):
        def write_extra(self, name: str, data: dict[str, Any]) -> None:
            raise RunWriteError(f"cannot write {self.run_dir / name}: Read-only file system")

    summary = _trial(tmp_path, "task.timeout_s=0.2", writer=NoShapes(tmp_path)).run()
    assert summary.status == "error" and "shapes.json: Read-only file system" in summary.reason
    assert "the trial had ended not_converged: timeout" in summary.reason and _on_disk(tmp_path)["status"] == "error"


# ---------------------------------------------------------------------------------------------- non-finite


def test_a_supervisor_stop_reason_stops_the_arms_with_that_reason(tmp_path: Path, monkeypatch) -> None:
    class Refusing(Supervisor):
        calls = 0

        def filter(self, twists: np.ndarray, grippers: list[Any], dt_s: float) -> Verdict:
            Refusing.calls += 1
            if Refusing.calls == 7:
                return Verdict(np.zeros_like(twists), stop_reason="non-finite twist for arm 1: [nan, 0, 0]", speed_scale=0.0)
            return super().filter(twists, grippers, dt_s)

    monkeypatch.setattr(runner, "Supervisor", Refusing)
    trial = _trial(tmp_path, "task.timeout_s=10")
    summary = trial.run()
    assert (summary.status, summary.reason, summary.iterations) == ("safety_stop", "non-finite twist for arm 1: [nan, 0, 0]", 7)
    assert trial.plugins.robot.stopped
    last = read_trace(str(tmp_path / "trace.jsonl"))[-1]
    assert np.allclose(last["commands"], 0.0)


def test_a_non_finite_step_is_never_commanded_and_the_record_says_why(tmp_path: Path, monkeypatch) -> None:
    real, calls = shape_stepping.shape_step, []

    def nan_at_5(*args: Any) -> LawStep:
        law = real(*args)
        calls.append(1)
        return LawStep(np.full_like(law.step, np.nan), law.gain_pinv, law.sigmas) if len(calls) == 5 else law

    monkeypatch.setattr(shape_stepping, "shape_step", nan_at_5)
    trial = _trial(tmp_path, "task.timeout_s=10")
    summary = trial.run()
    assert summary.status == "safety_stop" and summary.reason.startswith("non-finite shape step")
    rows = read_trace(str(tmp_path / "trace.jsonl"))
    assert "non-finite shape step" in rows[-1]["event"] and np.allclose(rows[-1]["commands"], 0.0)
    assert rows[-1]["targets"] == rows[-2]["targets"]  # the targets were not moved by the NaN step
    assert all(v is not None for r in rows for t in r["targets"] for v in t)
    assert trial.plugins.robot.stopped


def test_a_non_finite_estimate_is_never_commanded(tmp_path: Path) -> None:
    trial = _trial(tmp_path, "task.timeout_s=10")
    est = trial.plugins.estimator
    update, calls = est.update, []

    def nan_estimate(data: Any) -> Any:
        g = update(data)
        calls.append(1)
        if len(calls) == 3:  # Gamma0() refuses NaN; a plugin may still hand back a corrupted one
            g = copy.copy(g)
            object.__setattr__(g, "n0", g.n0 * np.nan)
        return g

    est.update = nan_estimate
    summary = trial.run()
    assert summary.status == "safety_stop" and "non-finite estimate" in summary.reason and trial.plugins.robot.stopped


# ---------------------------------------------------------------------------------------------- pause


def _pause_between(trial: Trial, first: int, last: int) -> AtIteration:
    """Pause after the record of iteration ``first`` (the next cycle holds), resume after ``last``."""
    toggle = trial.control.toggle_pause
    return AtIteration({first: lambda r: toggle(), last: lambda r: toggle()})


def test_a_long_pause_in_simulation_does_not_end_the_trial_stalled(tmp_path: Path) -> None:
    # 2 s paused against a 0.5 s stall clock: before, the first cycle after resuming ended it "stalled"
    trial = _trial(tmp_path, "task.timeout_s=0.8", "task.stall_s=0.5")
    trial.sinks.insert(0, _pause_between(trial, 20, 220))
    summary = trial.run()
    rows = read_trace(str(tmp_path / "trace.jsonl"))
    held = [r for r in rows if r["hold_reason"] == "paused"]
    assert len(held) == 200 and summary.held_cycles == 200
    assert {r["time_s"] for r in held} == {rows[21]["time_s"]}  # simulated time stood still...
    assert rows[21]["time_s"] == pytest.approx(0.21) and rows[221]["time_s"] == rows[21]["time_s"]  # ...until resumed
    assert summary.status == "not_converged" and summary.reason.startswith("timeout"), summary.reason
    # the timeout is 0.8 s of unpaused time (one cycle either way: the accumulated time decides whether
    # the cycle at 0.8 s runs); the paused cycles come on top
    assert summary.duration_s == pytest.approx(0.8, abs=0.011) and summary.iterations == round(summary.duration_s / 0.01) + 200
    assert summary.cycle_rate_hz == pytest.approx(100.0)  # the control rate, paused cycles excluded


def test_a_long_pause_does_not_release_the_fold_guard(tmp_path: Path) -> None:
    """The guard reports 'barrier' every cycle (its step unchanged): 3.5 s paused against a 2.5 s
    release timer must not release it — before, the first cycle after resuming did."""
    trial = _trial(tmp_path, "task.timeout_s=0.6", "task.stall_s=100", "controller.fold_release_s=2.5")
    assert trial.fold_guard is not None
    apply = trial.fold_guard.apply

    def always_barrier(step: np.ndarray, *args: Any) -> GuardResult:
        return GuardResult(step, apply(step, *args).margin, active=True, barrier=True)

    trial.fold_guard.apply = always_barrier  # type: ignore[method-assign]
    trial.sinks.insert(0, _pause_between(trial, 10, 360))
    summary = trial.run()
    rows = read_trace(str(tmp_path / "trace.jsonl"))
    assert sum(r["hold_reason"] == "paused" for r in rows) == 350
    assert not [r["event"] for r in rows if "fold guard released" in r["event"]]
    assert summary.reason.startswith("timeout") and summary.fold_barrier_cycles == summary.iterations - 350


def test_on_wall_time_paused_cycles_are_not_active_time() -> None:
    """Hardware clock (wall time): 10 ms cycles, 3.5 s paused after 1 s. The stall and release timers
    read ``active``, which leaves the pause out; ``now`` (the records' time) keeps the wall time."""
    wall = iter(np.arange(1, 10_000) * 0.01)
    clock = LoopClock(simulated=False, dt_s=0.01, t_wall0=0.0, wall=lambda: float(next(wall)))
    on_active, on_wall = ({"release": [], "stalled": []} for _ in range(2))
    monitors = [(ProgressMonitor(1.0, 10, 3.0, 0.02, 2.5), on_active, "active"), (ProgressMonitor(1.0, 10, 3.0, 0.02, 2.5), on_wall, "now")]
    for k in range(700):
        paused = 100 <= k < 450  # 350 cycles = 3.5 s
        clock.tick(paused)
        if paused:  # the loop feeds the monitor with unheld cycles only
            continue
        for monitor, seen, t in monitors:  # the error never improves after the first cycle, the barrier holds
            outcome = monitor.observe(50.0, getattr(clock, t), barrier=True)
            if outcome:
                seen[outcome].append(k)
    assert clock.now == pytest.approx(7.0) and clock.paused_s == pytest.approx(3.5) and clock.active == pytest.approx(3.5)
    assert clock.active_cycles == 350 and clock.cycle_rate_hz == pytest.approx(100.0)
    # on active time the release comes after 2.5 s of unpaused barrier: 150 cycles after the pause ended
    assert on_active["release"] and on_active["release"][0] == pytest.approx(450 + 150, abs=2)
    # on the wall clock (as before) the first cycle after the pause released it
    assert on_wall["release"][0] == 450


def test_simulated_clock_freezes_while_paused() -> None:
    clock = LoopClock(simulated=True, dt_s=0.01, t_wall0=0.0, wall=lambda: pytest.fail("simulation reads no wall clock"))
    for k in range(30):
        clock.tick(paused=10 <= k < 25)
    assert clock.now == clock.active == pytest.approx(0.15) and clock.paused_s == 0.0 and clock.active_cycles == 15


def test_a_non_finite_jacobian_or_a_failed_pseudo_inverse_stops_the_arms(tmp_path: Path, monkeypatch) -> None:
    """A Jacobian with a NaN (a model integrated into overflow) and one on which LAPACK's SVD does not
    converge both end the trial safety_stop with the reason, the arms stopped, nothing commanded from
    them (before: the NaN reached the law, whose SVD raised LinAlgError and the trial crashed)."""
    import dataclasses

    trial = _trial(tmp_path / "nan", "task.timeout_s=10")
    jac = trial.plugins.jacobian
    calls: list[int] = []

    def nan_at_4(compute: Any) -> Any:
        def patched(*args: Any, **kw: Any) -> Any:
            res = compute(*args, **kw)
            calls.append(1)
            return dataclasses.replace(res, J=res.J * np.nan) if len(calls) == 4 else res
        return patched

    # the loop calls compute, or compute_with when it carries the fit's directions (both counted)
    jac.compute, jac.compute_with = nan_at_4(jac.compute), nan_at_4(jac.compute_with)
    summary = trial.run()
    assert summary.status == "safety_stop" and "non-finite Jacobian" in summary.reason and trial.plugins.robot.stopped
    rows = read_trace(str(tmp_path / "nan" / "trace.jsonl"))
    assert np.allclose(rows[-1]["commands"], 0.0)

    def no_convergence(*args: Any) -> LawStep:
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(shape_stepping, "shape_step", no_convergence)
    trial = _trial(tmp_path / "svd", "task.timeout_s=10")
    summary = trial.run()
    assert summary.status == "safety_stop" and "pseudo-inverse failed (SVD did not converge)" in summary.reason
    assert trial.plugins.robot.stopped
