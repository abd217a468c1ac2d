"""``dloctl run ... ui=tui``: a trial with the terminal UI attached.

The trial runs in a Textual worker thread; the UI sees it only through :class:`TuiSink` (records in)
and the trial's :class:`~dloctl.loop.control.LoopControl` (requests out), so nothing here can bypass the
safety supervisor, and the loop never waits on the screen: the sink appends each record to a buffer and
posts at most one wake-up message until the UI drains it; the UI drains and repaints at most every
``refresh_period_s``. A slow terminal therefore drops display frames, never control cycles.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import threading
import time
from typing import Any, Protocol

from textual import on, work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.message import Message
from textual.timer import Timer
from textual.widgets import Footer, Static
from textual.worker import Worker, WorkerState

from dloctl import signals as interrupts
from dloctl.loop.control import LoopControl
from dloctl.loop.records import STATUS_ERROR, IterationRecord, RunSetup, TrialSummary
from dloctl.signals import interrupt_reason, signal_count
from dloctl.tui.confirm import ConfirmScreen
from dloctl.tui.dashboard import HELP_TEXT, TrialDashboard, title_of
from dloctl.tui.help import HelpScreen
from dloctl.tui.view import TrialView, num

__all__ = ["TrialApp", "TuiSink", "SteerableTrial", "run_trial_with_tui"]

REFRESH_PERIOD_S = 0.1  # ~10 Hz: smooth enough to steer by, cheap enough to leave the loop its CPU
TRIAL_ACTIONS = ("pause", "safe_stop", "gain")  # the steering actions: offered (footer) only while the trial runs
STEERING_KEYS = "space,s,plus,equals_sign,minus"  # their keys, which once the trial is over only say so
ENDED_NOTICE = "the trial has ended"  # what a key that steers the trial says once it is over
CTRL_C_REASON = "interrupted by ctrl+c in the terminal UI"


class SteerableTrial(Protocol):
    """What the UI needs of a trial (``dloctl.loop.runner.Trial`` has it): its control handle, its
    sink list (the UI appends its own sink) and ``run()``, which the UI calls in a worker thread."""

    control: LoopControl
    sinks: list[Any]

    def run(self) -> TrialSummary: ...


class TrialStarted(Message):
    """The trial's setup (setup.json, typed), posted once by :meth:`TuiSink.on_start`."""

    def __init__(self, setup: RunSetup) -> None:
        super().__init__()
        self.setup = setup


class RecordsPending(Message):
    """New records wait in the sink's buffer (posted once per drain, however many arrive)."""


class TrialEnded(Message):
    def __init__(self, summary: TrialSummary) -> None:
        super().__init__()
        self.summary = summary


class TuiSink:
    """The loop's side of the UI: called in the trial's thread, never blocks beyond a short lock."""

    def __init__(self, app: App[Any]) -> None:
        self._app = app
        self._lock = threading.Lock()
        self._pending: list[IterationRecord] = []
        self._posted = False

    def _post(self, message: Message) -> None:
        # RuntimeError: the UI's event loop is already closed; the control loop must carry on regardless
        with contextlib.suppress(RuntimeError):
            self._app.post_message(message)

    def on_start(self, setup: RunSetup) -> None:
        self._post(TrialStarted(setup))

    def on_iteration(self, record: IterationRecord) -> None:
        with self._lock:
            self._pending.append(record)
            if self._posted:
                return
            self._posted = True
        self._post(RecordsPending())

    def on_end(self, summary: TrialSummary) -> None:
        self._post(TrialEnded(summary))

    def take(self) -> list[IterationRecord]:
        """All records since the last call (UI thread)."""
        with self._lock:
            out, self._pending, self._posted = self._pending, [], False
        return out


class TrialApp(App[TrialSummary | None]):
    """Watch and steer one trial: space pause, s safe stop, +/- gain, q quit, ctrl+c interrupt, ? keys.

    ctrl+c (a priority binding, so no widget and not Textual's own "press ctrl+q to quit" takes it)
    ends a running trial as ``interrupted``, as SIGINT does outside the TUI, and quits once the loop
    has stopped the arms. Once the trial has ended the footer no longer offers the steering keys
    (:meth:`check_action`), and pressing one says the trial has ended.
    """

    BINDINGS = [
        Binding("space", "pause", "pause/resume"),
        Binding("s", "safe_stop", "safe stop"),
        Binding("plus,equals_sign", "gain(1)", "K+"),
        Binding("minus", "gain(-1)", "K-"),
        Binding(STEERING_KEYS, "ended", "", show=False),  # checked after the steering bindings: only once over
        Binding("q", "quit", "quit"),
        Binding("r", "recover", "recover the arms (asks y/n)", show=False),
        Binding("ctrl+c", "interrupt", "interrupt", show=False, priority=True),
        Binding("question_mark", "help", "keys"),
    ]
    ENABLE_COMMAND_PALETTE = False
    CSS = "#title { height: auto; max-height: 2; padding: 0 1; background: $primary-background; }"

    def __init__(self, trial: SteerableTrial, refresh_period_s: float = REFRESH_PERIOD_S) -> None:
        super().__init__()
        self.trial = trial
        self.control = trial.control
        self.refresh_period_s = refresh_period_s
        self.view = TrialView()
        self.sink = TuiSink(self)
        trial.sinks.append(self.sink)
        self.summary: TrialSummary | None = None  # as the UI has seen it
        self.result: TrialSummary | None = None  # what run() returned, set in the trial's thread
        self.error: BaseException | None = None
        self.finished = threading.Event()  # set when the trial's run() has returned
        self._signals0 = signal_count()  # a signal taken after this ends the trial and then closes the app
        self.started = False
        self._quitting = False
        self._last_draw = -math.inf
        self._timer: Timer | None = None
        self._signals_taken: dict[signal.Signals, Any] = {}  # signal -> the handler to hand back

    def compose(self) -> ComposeResult:
        yield Static("dloctl", id="title")
        yield TrialDashboard()
        yield Footer()

    def on_mount(self) -> None:
        self._take_signals()
        self.started = True
        self._run_trial()
        self._draw()

    # ------------------------------------------------------------------ signals
    def _take_signals(self) -> None:
        """While the app runs, SIGINT/SIGTERM are callbacks of its event loop instead of a
        ``KeyboardInterrupt`` raised into whatever Textual code the main thread is in (which Textual may
        swallow, leaving the app open): each one is counted as ``signals_as_interrupt`` counts it, the
        first ends the trial ``interrupted`` and closes the app once the loop has stopped the arms, the
        second only says so, a third closes the app at once (the loop is still asked to stop, and
        awaited). Only signals ``signals_as_interrupt`` handles are taken (the CLI's run, not a test's
        app), and they are handed back to it when the app unmounts."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            if interrupts.uses_interrupt_handler(sig):
                previous = signal.getsignal(sig)
                try:
                    loop.add_signal_handler(sig, self._on_signal, sig)
                except (RuntimeError, ValueError):  # not the main thread, or no signal support: leave it
                    continue
                self._signals_taken[sig] = previous

    def _give_signals_back(self) -> None:
        loop = asyncio.get_running_loop()
        while self._signals_taken:
            sig, previous = self._signals_taken.popitem()
            loop.remove_signal_handler(sig)
            interrupts.install(sig, previous)

    def _on_signal(self, sig: signal.Signals) -> None:
        count = interrupts.note_signal(sig)
        if count == 1:
            if self.finished.is_set():
                self.exit(self.summary)
                return
            self._quitting = True
            self.control.request_interrupt(interrupt_reason())
            if self._has_screen():
                self._draw()
        elif count == 2:
            self.notify("stopping the arms and writing the summary; signal again to close at once", timeout=5)
        else:
            self.exit(self.summary)

    def _ended_by_signal(self) -> bool:
        """The trial ended ``interrupted`` by SIGINT/SIGTERM (whose KeyboardInterrupt may have been
        swallowed instead of closing the app): the app closes as after ctrl+c."""
        return self.summary is not None and self.summary.status == "interrupted" and signal_count() > self._signals0

    def on_unmount(self) -> None:
        self._give_signals_back()
        # The app is shutting down (closed terminal, crash, a test leaving run_test) with the loop still
        # running: stop it safely now, since asyncio joins the worker thread before app.run() returns.
        if not self.finished.is_set():
            self.control.request_stop("the terminal UI closed")

    @work(thread=True, exit_on_error=False, name="trial")
    def _run_trial(self) -> TrialSummary:
        try:
            self.result = self.trial.run()
            return self.result
        except BaseException as err:
            self.error = err
            raise
        finally:
            self.finished.set()

    # ------------------------------------------------------------------ loop -> UI
    @on(TrialStarted)
    def _started(self, message: TrialStarted) -> None:
        # the setup does not carry the timeout: the trial's config does
        self.view.start(message.setup, num(getattr(getattr(getattr(self.trial, "cfg", None), "task", None), "timeout_s", None)))
        run_dir = message.setup.run_dir
        if run_dir:
            with contextlib.suppress(ValueError):  # another drive (Windows): keep it absolute
                run_dir = os.path.relpath(run_dir)
        # a live viewer streaming the run (viz=foxglove): where to connect (a sink with a viewer_address)
        viewer = next((a for sink in self.trial.sinks if (a := getattr(sink, "viewer_address", None))), None)
        self.query_one("#title", Static).update(title_of(self.view, run_dir) + (f"   viewer {viewer}" if viewer else ""))

    @on(RecordsPending)
    def _pending(self) -> None:
        wait = self._last_draw + self.refresh_period_s - time.monotonic()
        if wait <= 0:
            self._draw()
        elif self._timer is None:
            self._timer = self.set_timer(wait, self._draw)

    @on(TrialEnded)
    def _ended(self, message: TrialEnded) -> None:
        self._end(message.summary)

    def on_worker_state_changed(self, event: Worker.StateChanged) -> None:
        if event.worker.name != "trial" or event.state not in (WorkerState.SUCCESS, WorkerState.ERROR):
            return
        if event.state == WorkerState.SUCCESS and isinstance(event.worker.result, TrialSummary):
            self._end(event.worker.result)
        elif self.summary is None:  # run() itself raised (a sink failed): say so, the arms were stopped
            err = event.worker.error
            self._end(TrialSummary(STATUS_ERROR, f"{type(err).__name__}: {err}", self.view.iterations, math.nan,
                                   math.nan, math.nan, None, 0.0, 0.0))
        if self._quitting or self._ended_by_signal():
            self.exit(self.summary)

    def _end(self, summary: TrialSummary) -> None:
        if self.summary is None:
            self.summary = summary
        self.view.end(self.summary)
        if not self._has_screen():
            # the worker's last state change can arrive while the app is already shutting down
            # (its screens popped): there is nothing left to draw
            return
        self.refresh_bindings()
        self._draw(force=True)

    def _has_screen(self) -> bool:
        try:
            return bool(self._screen_stack)
        except (KeyError, IndexError):  # a mode already torn down at shutdown
            return False

    def _draw(self, force: bool = False) -> None:
        if self._timer is not None:
            self._timer.stop()
            self._timer = None
        for record in self.sink.take():
            self.view.add(record)
        self._last_draw = time.monotonic()
        state = detail = None
        if not self.view.finished and (self.control.interrupt_reason or self.control.stop_reason):
            state, detail = "stopping", self.control.interrupt_reason or self.control.stop_reason
        self.query_one(TrialDashboard).show(self.view, state, detail, force=force)

    # ------------------------------------------------------------------ UI -> loop
    def _trial_over(self) -> bool:
        """The trial's loop is over: a steering key changes nothing then."""
        return self.finished.is_set() or self.view.finished

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        """Steering actions run (and the footer shows their keys) only while the trial runs; afterwards
        their keys reach ``ended``, which says so."""
        if action in TRIAL_ACTIONS:
            return not self._trial_over()
        if action == "ended":
            return self._trial_over()
        return True

    def action_ended(self) -> None:
        self.notify(ENDED_NOTICE, timeout=3)

    def action_pause(self) -> None:
        paused = self.control.toggle_pause()
        self.notify("paused: the arms hold" if paused else "resumed", timeout=2)

    def action_safe_stop(self) -> None:
        self.control.request_stop()
        self._draw()

    def action_gain(self, steps: int) -> None:
        gain = self.control.change_gain(steps)
        self.notify(f"K = {gain:.4g}  [{self.control.gain_min:g}, {self.control.gain_max:g}]", timeout=2)

    def action_interrupt(self) -> None:
        """ctrl+c: end a running trial as interrupted (the loop stops the arms), then quit; quit at once
        if it is over."""
        if self.finished.is_set() or not self.started:
            self.exit(self.summary)
            return
        self._quitting = True
        self.control.request_interrupt(CTRL_C_REASON)
        self._draw()

    def action_help(self) -> None:
        self.push_screen(HelpScreen(HELP_TEXT))

    def action_recover(self) -> None:
        """``r``: after a trial has ended (a reflex stops it ``safety_stop``), clear the arms' errors — an
        explicit operator action, confirmed with ``y``. A fresh instance of the trial's robot plugin is
        built from the same config and context, opened, asked to ``recover()`` and closed; nothing
        restarts the trial. Robots without ``recover()`` say so."""
        if not self._trial_over():
            self.notify("recover: only once the trial has ended (s: safe stop first)", timeout=4)
            return
        cfg, ctx = getattr(self.trial, "cfg", None), getattr(self.trial, "context", None)
        from dloctl import registry

        name = str(getattr(getattr(cfg, "robot", None), "name", "") or "")
        try:
            cls = registry.load_class("robot", name) if name else None
        except Exception:  # noqa: BLE001  # a broken plugin: nothing to recover with
            cls = None
        if cls is None or ctx is None or not callable(getattr(cls, "recover", None)):
            self.notify(f"recover: robot {name or '?'} has no error recovery", timeout=4)
            return

        def answered(yes: bool | None) -> None:
            if yes:
                self.notify("recovering the arms ...", timeout=3)
                self._recover(name, dict(cfg.robot.params), ctx)  # type: ignore[union-attr]
            else:
                self.notify("recover: not confirmed; nothing done", timeout=3)

        self.push_screen(ConfirmScreen(f"Recover the arms of robot {name} from their errors? They may move when released.\n"
                                       "Check that the cell is clear and the object is safe.", "recover the arms"), answered)

    @work(thread=True, exit_on_error=False, name="recover")
    def _recover(self, name: str, params: dict[str, Any], ctx: Any) -> None:
        from dloctl import registry
        from dloctl.errors import DloctlError

        try:
            robot: Any = registry.build("robot", name, params, ctx)  # a robot with recover(), checked by action_recover
            robot.open()
            try:
                lines = list(robot.recover())
            finally:
                robot.close()
        except DloctlError as err:
            self.call_from_thread(self.notify, f"recover failed: {err}", severity="error", timeout=8)
            return
        self.call_from_thread(self.notify, "\n".join(lines) or "recovered", timeout=8)

    async def action_quit(self) -> None:
        """Quit; a running trial is safe-stopped first and the app exits when its loop has ended."""
        if self.finished.is_set() or not self.started:
            self.exit(self.summary)
            return
        self._quitting = True
        self.control.request_stop("operator quit the terminal UI")
        self._draw()


def run_trial_with_tui(trial: SteerableTrial) -> TrialSummary:
    """Run ``trial`` with the TUI attached; returns its summary once its loop has ended."""
    app = TrialApp(trial)
    try:
        try:
            app.run()
        except KeyboardInterrupt:
            # SIGTERM (or SIGINT from outside the terminal) turned into KeyboardInterrupt by the CLI, in
            # this, the UI's thread: the trial's loop runs on in its worker and must end interrupted
            trial.control.request_interrupt(interrupt_reason())
            if app.started:
                app.finished.wait()
    finally:
        if app.started and not app.finished.is_set():  # normally on_unmount has already asked
            trial.control.request_stop("the terminal UI closed")
            app.finished.wait()
    if app.result is not None:
        return app.result
    if app.error is not None:
        raise app.error
    summary = TrialSummary("error", "the terminal UI could not start, so the trial did not run", 0,
                           math.nan, math.nan, math.nan, None, 0.0, 0.0)
    for sink in trial.sinks:
        if sink is not app.sink:
            sink.on_end(summary)
    return summary
