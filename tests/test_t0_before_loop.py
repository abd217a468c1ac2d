"""The estimator's t = 0 search before the loop (``task.t0_search=before_loop``, or ``auto`` on a wall
clock) is on none of the loop's timers: a wall clock starts when cycle 0 does (:meth:`Trial._begin`), so
neither the supervisor's stale-frame rule, the timeout and stall timers nor the period accounting count it.

Before that fix the loop's clock started before the set-up: cycle 0 ran at loop time 0 although the search
had taken its seconds on the wall clock, so the frame cycle 0 read counted as new at 0, and cycle 1 — on the
same frame, a few ms later on the wall clock — saw it as old as the search ("perception stale for 2.96 s"
in a frame-paced trial beside a second test worker). Here the search is made slower than the staleness
limit (``controller.safety.stale_timeout_s``, 0.5 s by default) on purpose: both a realtime-paced and a
frame-paced trial run their cycles; the frame read before the search only seeds Γ̂0, and one that is not
followed by a newer one is as old as it really is in cycle 0 (a stale stop there, no motion commanded on
it). A simulated trial (``clock=sim``) under ``auto`` keeps its search in cycle 0, bit for bit.

The fakes are tests/test_hardware_setup.py's (two world-less arms, degenerate markers all at one point);
nothing here asserts a duration: the slow search's ``sleep`` bounds times from below only.
Real time: ~4 s (three trials with a 0.8 s search, paced at 10 ms)."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from loop_helpers import run_config
from test_hardware_setup import LOG, POINTS, Bot, Cam, CamConfig, _cfg

from dloctl import registry
from dloctl.contracts import Frame, FrameWaiting
from dloctl.loop.runner import Trial, build_trial
from dloctl.loop.sinks import RunWriter

pytestmark = pytest.mark.xdist_group("realtime")  # real-time trials: one worker at a time

SEARCH_S = 0.8  # the slowed t = 0 search [s]: longer than the default stale_timeout_s (0.5 s)
FRAME_PERIOD_S = 0.1  # the fake camera's frame period [s]: well above a cycle's compute, below the timeout


@dataclass
class SlowCamConfig:
    period_s: float = FRAME_PERIOD_S


class SlowCam(Cam):
    """Degenerate markers (Cam's) in frames ``period_s`` of wall time apart: a read returns a new frame
    (its seq + 1, captured then) once ``period_s`` has passed since the last new one, else that one
    again, stamped with its capture on the loop's clock (``now_s`` minus its wall age, as optitrack
    does). So a cycle that follows another within ``period_s`` reads the same frame — deterministically,
    whatever the machine's load, as long as a cycle computes in less than ``period_s``. A
    :class:`FrameWaiting`: ``wait_frame`` sleeps until the next frame is due."""

    Config = SlowCamConfig  # type: ignore[assignment]  # Cam's config has no period

    def __init__(self, config: SlowCamConfig, context: Any) -> None:
        super().__init__(CamConfig(), context)
        self.period_s = config.period_s
        self.captured = -math.inf  # perf_counter [s] of the newest frame's capture
        self.read_seq = 0

    def _due(self) -> float:
        return self.captured + self.period_s

    def read(self, now_s: float) -> Frame:
        t = time.perf_counter()
        if t >= self._due():
            self.seq += 1
            self.captured = t
        self.read_seq = self.seq
        return Frame(now_s - (t - self.captured), np.tile(np.array([0.1, 0.0, 0.0]), (self.n_c, 1)), self.seq)

    def wait_frame(self, timeout_s: float) -> bool:
        left = self._due() - time.perf_counter()
        if left > max(0.0, timeout_s):
            time.sleep(max(0.0, timeout_s))
            return False
        time.sleep(max(0.0, left))
        return True


class FrozenCam(SlowCam):
    """SlowCam whose stream stops after its first frame, and which does not know its frames' capture time
    (stamp NaN: only the frame number says a frame is new)."""

    def read(self, now_s: float) -> Frame:
        self.seq = self.read_seq = 1
        return Frame(math.nan, np.tile(np.array([0.1, 0.0, 0.0]), (self.n_c, 1)), 1)


@pytest.fixture
def fakes(monkeypatch: pytest.MonkeyPatch) -> None:
    real = registry.load_class
    cams = {"bot": Bot, "slowcam": SlowCam, "frozencam": FrozenCam}
    monkeypatch.setattr(registry, "load_class", lambda group, name: cams.get(name) or real(group, name))
    LOG.clear()


class Rows:
    """A sink keeping the setup and every record."""

    def __init__(self) -> None:
        self.setup: Any = None
        self.rows: list[Any] = []

    def on_start(self, setup: Any) -> None:
        self.setup = setup

    def on_iteration(self, rec: Any) -> None:
        self.rows.append(rec)

    def on_end(self, summary: Any) -> None: ...


def _slow_search(monkeypatch: pytest.MonkeyPatch, trial: Trial) -> list[float]:
    """Make the trial's t = 0 search (its estimator's ``initialize``) sleep ``SEARCH_S`` first; returns the
    list the perf_counter time at the end of each search is appended to."""
    est = trial.plugins.estimator
    initialize, ended = est.initialize, []

    def slow(data: Any) -> Any:
        time.sleep(SEARCH_S)
        out = initialize(data)
        ended.append(time.perf_counter())
        return out

    monkeypatch.setattr(est, "initialize", slow)
    return ended


def _trial(monkeypatch: pytest.MonkeyPatch, cam: str, clock: str, iterations: int) -> tuple[Trial, Rows, list[float]]:
    rc = _cfg("task.target=points", POINTS, f"task.max_iterations={iterations}", f"clock={clock}", "task.t0_search=before_loop")
    rc.perception.name = cam
    sink = Rows()
    trial = build_trial(rc, [sink])
    return trial, sink, _slow_search(monkeypatch, trial)


@pytest.mark.parametrize("clock", ["realtime", "frame"])
def test_a_slow_search_before_the_loop_is_not_counted_as_frame_age(fakes: None, monkeypatch: pytest.MonkeyPatch, clock: str) -> None:
    """The search (0.8 s) ran before the loop, and the trial then runs all its cycles: the frames' ages
    stay below the stale limit (the camera's 0.1 s period bounds them), the loop's clock started after
    the search ended, and cycle 0's record says how long the search took. Fails before the fix: stopped
    at cycle 1, "perception stale for 0.8x s"."""
    trial, sink, ended = _trial(monkeypatch, "slowcam", clock, 25)
    assert clock != "frame" or isinstance(trial.plugins.perception, FrameWaiting)
    summary = trial.run()
    assert sink.setup.t0_before_loop and len(ended) == 1, sink.setup  # the search ran once, before the loop
    assert summary.iterations == 25 and summary.status == "not_converged", (summary.status, summary.reason)
    assert "stale" not in summary.reason and summary.clock == clock
    timeout = trial.cfg.controller.safety.stale_timeout_s
    ages = [r.frame_age_s for r in sink.rows]
    assert max(ages) < timeout, ages
    assert trial._state.clock.t_wall0 >= ended[0]  # the loop's clock started after the search
    assert sink.rows[0].time_s == 0.0  # loop time 0 is cycle 0's start (not the set-up's)
    event = sink.rows[0].event
    assert event.startswith("t = 0 search before the loop: "), event
    assert float(event.split(": ")[1].split(" s")[0]) >= SEARCH_S  # the search's own wall time, reported
    assert {dt for e, dt in LOG if e == "command"} == {trial.cfg.controller.dt_s}


def test_a_frame_read_before_the_search_is_as_old_as_it_is_in_cycle_0(fakes: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """A stream that stopped after the frame the search ran on (no newer frame, no capture stamp): cycle 0
    finds that frame again, and it is not new — it is as old as the search (0.8 s > 0.5 s): the supervisor
    stops the arms in cycle 0, before any motion is commanded on it. (Before the fix it counted as new
    in cycle 0, which commanded a step on it; the stale stop came one cycle later.)"""
    trial, sink, ended = _trial(monkeypatch, "frozencam", "realtime", 25)
    summary = trial.run()
    assert sink.setup.t0_before_loop and len(ended) == 1
    assert summary.status == "safety_stop" and summary.reason.startswith("perception stale for"), (summary.status, summary.reason)
    assert summary.iterations == 1 and sink.rows[0].frame_age_s >= SEARCH_S, [r.frame_age_s for r in sink.rows]
    assert np.all(np.asarray(sink.rows[0].commands) == 0.0), sink.rows[0].commands  # nothing moved on the stale frame
    assert "stop" in [e for e, _ in LOG]


def _deterministic(run_dir: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """trace.jsonl's rows and summary.json without their wall-clock fields (the golden check's filter:
    wall_s, the rates, t_*, timing_ms)."""
    wall = {"wall_s", "compute_rate_hz", "wall_rate_hz", "run_dir"}
    rows = [{k: v for k, v in json.loads(line).items() if k not in wall and not k.startswith("t_") and k != "timing_ms"}
            for line in (run_dir / "trace.jsonl").read_text().splitlines()]
    s = json.loads((run_dir / "summary.json").read_text())
    return rows, {k: v for k, v in s.items() if k not in wall and "time_ms" not in k and not k.startswith("timing")}


def test_a_simulated_trial_under_auto_keeps_its_search_in_cycle_0_bit_for_bit(tmp_path: Path) -> None:
    """clock=sim: ``auto`` is ``in_loop`` (the golden recordings' behaviour): the same trace rows and summary,
    bit for bit, and setup.json says the search was not before the loop."""
    out = {}
    for mode in ("auto", "in_loop"):
        d = tmp_path / mode
        cfg = run_config("object=steel_cable", "seed=3", "task.max_iterations=12", f"task.t0_search={mode}", "record=none")
        cfg.run_dir = str(d)
        summary = build_trial(cfg, [RunWriter(d)]).run()
        assert summary.clock == "sim" and summary.iterations == 12, summary
        assert json.loads((d / "setup.json").read_text())["t0_before_loop"] is False
        out[mode] = _deterministic(d)
    assert out["auto"] == out["in_loop"]
