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


def test_space_pauses_the_arms_hold_and_simulated_time_stands_still(tmp_path: Path) -> None:
    trial = build_trial(tmp_path, "task.timeout_s=0.5")  # 50 unpaused simulated cycles: the trial ends by itself

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            press(app, "space")
            await until(pilot, lambda: app.view.pauses.cycles >= 20, what="20 paused cycles")
            press(app, "space")
            await until(pilot, lambda: app.finished.is_set(), what="the timeout")
            await until(pilot, lambda: app.view.finished, what="the final screen")
            # the pause's cycles are counted as paused, not as held (issue 28)
            status = text_of(app, "#status")
            assert f"paused {app.view.pauses.cycles} cycles" in status and "held cycles" not in status
            assert app.view.held_cycles == 0

    run(scenario())
    rows = trace_rows(tmp_path)
    paused_at = next(i for i, r in enumerate(rows) if r["event"] == "paused")
    resumed_at = next(i for i, r in enumerate(rows) if r["event"] == "resumed")
    held = rows[paused_at:resumed_at]
    assert len(held) >= 20 and all(r["held"] and r["hold_reason"] == "paused" for r in held)
    assert all(np.allclose(r["commands"], 0.0) for r in held)  # the supervisor's hold: zero twists
    grippers = np.array([r["grippers"] for r in held])
    assert np.abs(grippers - grippers[0]).max() < 1e-9  # the arms stay where they were
    # simulated time does not advance while paused: every held cycle, and the first one after, share one time
    assert {r["time_s"] for r in rows[paused_at:resumed_at + 1]} == {rows[paused_at]["time_s"]}
    assert not any(r["held"] for r in rows[resumed_at:])
    summary = _summary(tmp_path)
    assert summary["status"] == "not_converged" and summary["reason"].startswith("timeout")
    assert summary["held_cycles"] == len(held)
    # the timeout counts unpaused cycles only: 0.5 s at dt 0.01 s, plus the paused ones
    assert summary["iterations"] - len(held) == pytest.approx(0.5 / 0.01, abs=1)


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


def test_ctrl_c_stops_the_trial_and_ends_it_interrupted(tmp_path: Path) -> None:
    trial = build_trial(tmp_path, *ENDLESS)

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations > 0, what="the first iteration")
            press(app, "ctrl+c")
            await until(pilot, lambda: not app.is_running, what="the app to exit")
        assert app.return_value is not None and app.return_value.status == "interrupted"

    run(scenario())
    summary = _summary(tmp_path)
    assert summary["status"] == "interrupted" and summary["reason"] == tui_app.CTRL_C_REASON
    assert summary["iterations"] == len(trace_rows(tmp_path)) > 0
    assert trial.plugins.robot.stopped  # the loop stopped the arms before it ended


def test_steering_keys_after_the_end_say_the_trial_has_ended(tmp_path: Path) -> None:
    trial = build_trial(tmp_path, "task.timeout_s=0.2")
    notices: list[str] = []

    async def scenario() -> None:
        app = TrialApp(trial)
        app.notify = lambda message, **_: notices.append(str(message))  # type: ignore[method-assign]
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.finished, what="the timeout")
            gain = trial.control.gain
            for key in ("plus", "minus", "space", "s"):
                press(app, key)
            await until(pilot, lambda: len(notices) >= 4, what="four notices")
            assert notices == [tui_app.ENDED_NOTICE] * 4
            assert trial.control.gain == gain and not trial.control.paused and not trial.control.stop_reason
            assert "NOT CONVERGED" in text_of(app, "#status")

    run(scenario())
    assert _summary(tmp_path)["status"] == "not_converged"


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


@pytest.mark.parametrize("signals", [("SIGTERM",), ("SIGINT", "SIGTERM")])
def test_a_signal_during_the_cli_run_ends_the_trial_interrupted_and_closes_the_app(tmp_path: Path, signals) -> None:
    """Inside ``signals_as_interrupt`` (as under ``dloctl run ui=tui``) the app's event loop takes
    SIGINT/SIGTERM: the first ends the trial ``interrupted`` (arms stopped) and closes the app, a second
    one meanwhile changes nothing but a notice; afterwards the CLI's handler is back in place."""
    import os
    import signal as sig

    from dloctl import signals as dsignals

    trial = build_trial(tmp_path, *ENDLESS)
    notices: list[str] = []

    async def scenario() -> None:
        app = TrialApp(trial)
        app.notify = lambda message, **_: notices.append(str(message))  # type: ignore[method-assign]
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations > 0, what="the first iteration")
            assert dsignals.uses_interrupt_handler(sig.SIGTERM) is False  # the app's loop holds it now
            for name in signals:
                os.kill(os.getpid(), getattr(sig, name))
            await until(pilot, lambda: not app.is_running, what="the app to exit")
        assert app.return_value is not None and app.return_value.status == "interrupted"

    with dsignals.signals_as_interrupt():
        run(scenario())
        assert dsignals.uses_interrupt_handler(sig.SIGTERM) and dsignals.uses_interrupt_handler(sig.SIGINT)
        assert dsignals.last_signal() == signals[0] and dsignals.signal_count() == len(signals)
    summary = _summary(tmp_path)
    assert summary["status"] == "interrupted" and summary["reason"] == f"interrupted by {signals[0]}"
    assert trial.plugins.robot.stopped
    assert len(notices) == len(signals) - 1 and all("signal again" in n for n in notices)


def test_r_recovers_the_arms_only_after_the_end_and_only_when_confirmed(tmp_path: Path, monkeypatch) -> None:
    """``r`` while the trial runs says to stop first; afterwards it asks, ``n`` does nothing, ``y`` builds a
    fresh robot from the trial's config, opens it, calls ``recover()`` and closes it. (The robot here is a
    stand-in recording calls: the Franka plugin's recover() itself is tested against franky-sim.)"""
    from dloctl import registry

    calls: list[str] = []

    class Recoverable:
        def __init__(self, *a: object) -> None:
            pass

        def open(self) -> None:
            calls.append("open")

        def recover(self) -> list[str]:
            calls.append("recover")
            return ["arm 0: recovered"]

        def close(self) -> None:
            calls.append("close")

    trial = build_trial(tmp_path, *ENDLESS)
    notices: list[str] = []
    monkeypatch.setattr(registry, "load_class", lambda group, name: Recoverable)
    monkeypatch.setattr(registry, "build", lambda group, name, params, ctx: Recoverable())

    async def scenario() -> None:
        app = TrialApp(trial)
        app.notify = lambda message, **_: notices.append(str(message))  # type: ignore[method-assign]
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations > 0, what="the first iteration")
            press(app, "r")
            await until(pilot, lambda: any("only once the trial has ended" in n for n in notices), what="the refusal")
            press(app, "s")
            await until(pilot, lambda: app.view.finished, what="the safe stop")
            press(app, "r")
            await pilot.pause()
            press(app, "n")
            await until(pilot, lambda: any("not confirmed" in n for n in notices), what="the cancel")
            assert calls == []
            press(app, "r")
            await pilot.pause()
            press(app, "y")
            await until(pilot, lambda: any("arm 0: recovered" in n for n in notices), what="the recovery")
        assert calls == ["open", "recover", "close"]

    run(scenario())
    assert _summary(tmp_path)["status"] == "safety_stop"
