"""The keys steer a real short simulated trial (built as `dloctl run` builds it), through LoopControl only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_tui_support import ENDLESS, SIZE, build_trial, press, run, text_of, trace_rows, until

from dloctl.tui import app as tui_app
from dloctl.tui.app import TrialApp, run_trial_with_tui


def _summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))


def test_space_pauses_and_the_arms_hold(tmp_path: Path) -> None:
    trial = build_trial(tmp_path, "task.timeout_s=0.5")  # 50 simulated cycles: the trial ends by itself

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            press(app, "space")
            await until(pilot, lambda: app.finished.is_set(), what="the timeout")
            await until(pilot, lambda: app.view.finished, what="the final screen")
            assert "held cycles" in text_of(app, "#status")

    run(scenario())
    rows = trace_rows(tmp_path)
    paused_at = next(i for i, r in enumerate(rows) if r["event"] == "paused")
    held = rows[paused_at:]
    assert len(held) >= 10 and all(r["held"] and r["hold_reason"] == "paused" for r in held)
    assert all(np.allclose(r["commands"], 0.0) for r in held)  # the supervisor's hold: zero twists
    grippers = np.array([r["grippers"] for r in held])
    assert np.abs(grippers - grippers[0]).max() < 1e-9  # the arms stay where they were
    summary = _summary(tmp_path)
    assert summary["status"] == "not_converged" and summary["reason"].startswith("timeout")
    assert summary["held_cycles"] == len(held)


def test_s_safe_stops_the_trial(tmp_path: Path) -> None:
    trial = build_trial(tmp_path, *ENDLESS)

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations > 0, what="the first iteration")
            press(app, "s")
            await until(pilot, lambda: app.view.finished, what="the safety stop")
            status = text_of(app, "#status")
            assert "SAFETY STOP" in status and "safe stop requested by the operator" in status
            assert app.query_one("Footer") is not None and app.check_action("safe_stop", ()) is None

    run(scenario())
    summary = _summary(tmp_path)
    assert summary["status"] == "safety_stop" and summary["reason"] == "safe stop requested by the operator"
    assert summary["iterations"] == len(trace_rows(tmp_path))


def test_plus_minus_change_the_gain_within_bounds_and_the_trace_records_it(tmp_path: Path) -> None:
    trial = build_trial(tmp_path, *ENDLESS, "controller.gain=0.1", "controller.gain_max=0.11")

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations > 0, what="the first iteration")
            for key, gain in (("plus", 0.11), ("plus", 0.11), ("minus", 0.10)):  # the 2nd + hits gain_max
                press(app, key)
                await until(pilot, lambda g=gain: app.view.gain == pytest.approx(g) and trial.control.gain == g,
                            what=f"K {gain}")
            assert "K 0.1  [0.01, 0.11]" in text_of(app, "#errors")
            press(app, "s")
            await until(pilot, lambda: app.view.finished, what="the safety stop")

    run(scenario())
    rows = trace_rows(tmp_path)
    events = [(i, r["event"]) for i, r in enumerate(rows) if r["event"]]
    assert [e for _, e in events] == ["gain 0.1 -> 0.11", "gain 0.11 -> 0.1"]
    (up, _), (down, _) = events
    assert {r["gain"] for r in rows[:up]} == {0.1} and {r["gain"] for r in rows[up:down]} == {0.11}
    assert {r["gain"] for r in rows[down:]} == {0.1}


def test_q_quits_after_a_safe_stop(tmp_path: Path) -> None:
    trial = build_trial(tmp_path, *ENDLESS)

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations > 0, what="the first iteration")
            press(app, "q")
            await until(pilot, lambda: not app.is_running, what="the app to exit")
        assert app.return_value is not None and app.return_value.status == "safety_stop"

    run(scenario())
    assert _summary(tmp_path)["reason"] == "operator quit the terminal UI"


@pytest.mark.parametrize("how", ["q", "closed"])
def test_run_trial_with_tui_returns_once_the_loop_has_stopped(tmp_path: Path, monkeypatch, how: str) -> None:
    """The function `dloctl run ui=tui` calls: `q`, or the UI going away under a running trial (a closed
    terminal, a crash), both end the trial with a safety stop before it returns."""

    class Headless(TrialApp):
        def run(self, **kwargs):  # type: ignore[override]  # no terminal in tests
            return super().run(headless=True, size=SIZE)

        def _draw(self, force: bool = False) -> None:
            super()._draw(force)
            if self.view.iterations > 0 and not getattr(self, "_done", False):
                self._done = True
                self.call_later(self.action_quit) if how == "q" else self.exit()

    monkeypatch.setattr(tui_app, "TrialApp", Headless)
    trial = build_trial(tmp_path, *ENDLESS)
    summary = run_trial_with_tui(trial)
    assert summary.status == "safety_stop"
    assert summary.reason == ("operator quit the terminal UI" if how == "q" else "the terminal UI closed")
    assert _summary(tmp_path)["status"] == "safety_stop"
