"""Shared helpers of the TUI tests (no tests here): the recorded run, real short trials, panel text."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

DATA = Path(__file__).parent / "data" / "tui_run"
SIZE = (130, 42)  # every pilot and snapshot runs at this terminal size


def recorded() -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    """setup, trace rows and summary of the recorded rubber_band/biarm run (tests/data/tui_run)."""
    setup = json.loads((DATA / "setup.json").read_text(encoding="utf-8"))
    rows = [json.loads(line) for line in (DATA / "trace.jsonl").read_text(encoding="utf-8").splitlines()]
    summary = json.loads((DATA / "summary.json").read_text(encoding="utf-8"))
    return setup, rows, summary


def compose_config(run_dir: Path, *overrides: str) -> Any:
    """A RunConfig composed the way `dloctl run` composes it (dloctl/cli.py), for a short simulated trial."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from dloctl.cli import CONF_PACKAGE
    from dloctl.config import register_schemas

    register_schemas()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=CONF_PACKAGE, version_base="1.3"):
            cfg = compose(config_name="config", overrides=["object=rubber_band", "task=biarm", "seed=1", "ui=tui",
                                                           *overrides])
    finally:
        GlobalHydra.instance().clear()
    cfg.run_dir = str(run_dir)
    return OmegaConf.to_object(cfg)


def build_trial(run_dir: Path, *overrides: str) -> Any:
    """A real simulated Trial writing its run directory (RunWriter) into ``run_dir``."""
    from dloctl.loop.runner import build_trial as build
    from dloctl.loop.sinks import RunWriter

    return build(compose_config(run_dir, *overrides), [RunWriter(run_dir)])


def text_of(app: Any, selector: str) -> str:
    """Plain text a panel shows: a Static's content or a plot's rendering."""
    widget = app.query_one(selector)
    content = widget.content if hasattr(widget, "content") else widget.render()
    return content.plain if hasattr(content, "plain") else str(content)


async def until(pilot: Any, condition: Callable[[], bool], timeout_s: float = 60.0, what: str = "") -> None:
    """Let the app run until ``condition()`` holds (fails the test after ``timeout_s`` of wall time: a
    liveness bound, not a speed check — 15 s ran out once in a cold-cache full-suite run, where a trial's
    first cycle may compile the rod kernels)."""
    t_end = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what or condition}")
        await pilot.pause(0.02)


def trace_rows(run_dir: Path) -> list[dict[str, Any]]:
    from dloctl.loop.records import read_trace

    return read_trace(str(run_dir / "trace.jsonl"))


def run(coro: Any) -> Any:
    return asyncio.run(coro)


# A trial that never ends by itself: converging, stalling and the limits are pushed out of reach, so a
# test decides when it stops (with `s` or `q`) and no key press can race the trial's own end.
ENDLESS = ("task.timeout_s=86400", "task.max_iterations=100000000", "task.window=100000", "task.stall_s=86400")

_CHARS = {"space": " ", "plus": "+", "minus": "-", "question_mark": "?", "equals_sign": "=", "ctrl+c": "\x03"}


def press(app: Any, key: str) -> None:
    """Deliver one key to ``app`` the way its terminal driver does (``Driver.send_message`` posts the
    same event). ``Pilot.press`` waits for the process to go idle, which a free-running simulated loop
    in another thread never lets happen, so with a live trial the tests press keys like this and wait
    for the effect they expect with :func:`until`."""
    from textual import events

    app.post_message(events.Key(key, _CHARS.get(key, key if len(key) == 1 else None)))


class ReplayTrial:
    """A stand-in for ``dloctl.loop.runner.Trial`` (``control``, ``sinks``, ``run()``) that plays a
    recorded trace through the sinks and honours :class:`LoopControl` as the loop does: events taken
    every cycle into ``event``, the current gain recorded, a paused control holds (held cycles with
    hold_reason "paused", zero commands, the frame unchanged, simulated time frozen), a stop request
    ends with a safety stop, an interrupt request as interrupted.

    ``gated``: each cycle waits for :meth:`release`, so a test can check the panels after exactly the
    iterations it has let through.
    """

    def __init__(self, gated: bool = False) -> None:
        from dloctl.loop.control import LoopControl

        self.setup, self.rows, self.summary = recorded()
        lo, hi = self.setup["gain_bounds"]
        self.control = LoopControl(self.rows[0]["gain"], lo, hi, 0.01)
        self.sinks: list[Any] = []
        self._gate = threading.Semaphore(0) if gated else None

    def release(self, cycles: int) -> None:
        for _ in range(cycles):
            assert self._gate is not None
            self._gate.release()

    def _wait_for_release(self) -> bool:
        """Block until the test releases a cycle; False if the app closes meanwhile (its unmount asks
        for a stop), so that leaving ``run_test`` never waits on a gated replay."""
        assert self._gate is not None
        while not self._gate.acquire(timeout=0.02):
            if self.control.stop_reason == "the terminal UI closed":
                return False
        return True

    def run(self) -> Any:
        import dataclasses
        import math

        from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary

        names = {f.name for f in dataclasses.fields(IterationRecord)}
        setup = RunSetup.from_dict(self.setup)  # typed, as the loop hands it to its sinks
        for sink in self.sinks:
            sink.on_start(setup)
        k = i = held = 0
        status, reason = self.summary["status"], self.summary["reason"]
        last = self.rows[0]
        while i < len(self.rows):
            if self._gate is not None and not self._wait_for_release():
                status, reason = "safety_stop", self.control.stop_reason
                break
            if self.control.interrupt_reason:  # taken at the start of a cycle, as the loop does
                status, reason = "interrupted", self.control.interrupt_reason
                break
            if self.control.stop_reason:
                status, reason = "safety_stop", self.control.stop_reason
                break
            # a paused simulated cycle does not advance time: it has the time of the next cycle to run
            row = {n: (math.nan if v is None else v) for n, v in self.rows[i].items() if n in names}
            row.update(iteration=k, event=self.control.take_events(), gain=self.control.gain)
            if self.control.paused:
                held += 1
                # a fresh (noisy) frame every cycle, as the simulated camera delivers while the arms hold
                markers = [[c + 1e-9 * k for c in p] for p in row["markers"]]
                row.update(held=True, markers=markers, hold_reason="paused", sigma_min=math.nan, gamma_next=[],
                           updated=False, commands=[[0.0] * 6 for _ in row["commands"]],
                           timing_ms={p: row["timing_ms"][p] for p in ("perception", "robot", "cycle")})
            else:
                i += 1
            record, last = IterationRecord(**row), row
            for sink in self.sinks:
                sink.on_iteration(record)
            k += 1
        # the recorded summary.json predates the three rates: from_dict maps its loop_rate_hz
        summary = dataclasses.replace(TrialSummary.from_dict(self.summary), status=status, reason=reason, iterations=k,
                                      held_cycles=held, final_mean_error_mm=last["mean_error_mm"],
                                      final_max_error_mm=last["max_error_mm"])
        for sink in self.sinks:
            sink.on_end(summary)
        return summary
