"""``dloctl monitor [RUN_DIR | BAG]``: watch a run (or a battery of runs) from its files on disk.

It follows the trace another process is writing, so a second terminal can watch a trial started with
any ``ui``; a finished run is shown whole, with its summary's status (an ``interrupted`` run as
interrupted). A run without a summary whose owning process (``.lock``) is gone is shown as ``died``.
It is read-only: steering keys belong to the terminal running the trial (``ui=tui``). With no argument
it picks the newest run under ``runs/``. ``dloctl monitor BAG`` shows the run a dloctl bag recorded (its
config, setup, trace and summary copied to a temporary run directory, removed on exit).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.widgets import Footer, Static

from dloctl.errors import DloctlError
from dloctl.tui.dashboard import TrialDashboard, title_of
from dloctl.tui.follow import TraceFollower, is_battery, is_run_dir, newest_run
from dloctl.tui.help import HelpScreen
from dloctl.tui.runstatus import DIED, KILLED_S, MONITOR_HELP, died_detail, display_path, run_status
from dloctl.tui.view import TrialView

__all__ = ["MonitorApp", "main", "run_status", "died_detail", "DIED", "KILLED_S", "POLL_PERIOD_S"]

POLL_PERIOD_S = 0.2  # how often the files are looked at; also bounds the repaint rate (5 Hz)
EXIT_OK, EXIT_USAGE = 0, 2  # as dloctl.cli

USAGE = """usage: dloctl monitor [RUN_DIR | BAG]

Watch a run directory (setup.json / trace.jsonl / summary.json) while it is written, or a finished one;
a directory of run directories (a sweep) shows a table of its trials; a dloctl bag (rosbag2 directory,
.mcap, .bag) shows the run it recorded. Default: the newest run under runs/."""

class MonitorApp(App[None]):
    """One run: the same dashboard as ``ui=tui``, fed from the run directory."""

    BINDINGS = [Binding("q", "quit", "quit"), Binding("question_mark", "help", "keys")]
    ENABLE_COMMAND_PALETTE = False
    CSS = "#title { height: auto; max-height: 2; padding: 0 1; background: $primary-background; }"

    def __init__(self, run_dir: Path, clock: Callable[[], float] = time.time,
                 poll_period_s: float = POLL_PERIOD_S) -> None:
        super().__init__()
        self.run_dir = Path(run_dir)
        self.clock = clock  # wall clock, compared with file times (tests freeze it)
        self.poll_period_s = poll_period_s
        self.follower = TraceFollower(self.run_dir)
        self.view = TrialView()
        self._shown: tuple[object, ...] | None = None

    def compose(self) -> ComposeResult:
        yield Static("dloctl monitor", id="title")
        yield TrialDashboard()
        yield Footer()

    def on_mount(self) -> None:
        self.poll()
        self.set_interval(self.poll_period_s, self.poll)

    def poll(self) -> None:
        had_setup = self.follower.setup is not None
        rows = self.follower.poll()
        for row in rows:
            self.view.add(row)
        if self.follower.setup is not None and not had_setup:
            self.view.start(self.follower.setup, self.follower.timeout_s)
        if self.follower.summary is not None and not self.view.finished:
            self.view.end(self.follower.summary)
        state, detail = run_status(self.view, self.follower, self.clock())
        shown = (self.view.iterations, self.follower.setup is not None, self.view.finished, state, detail)
        if shown == self._shown and not rows:
            return  # nothing new: leave the screen alone
        self._shown = shown
        where = "monitor " + display_path(self.run_dir)
        self.query_one("#title", Static).update(title_of(self.view, where))
        self.query_one(TrialDashboard).show(self.view, state, detail, force=True)  # polled at 5 Hz

    def action_help(self) -> None:
        self.push_screen(HelpScreen(MONITOR_HELP))


def _fail(message: str) -> int:
    print(f"dloctl: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def main(args: list[str]) -> int:
    """``dloctl monitor [RUN_DIR]``; returns the exit code (2: no such run)."""
    if any(a in ("-h", "--help") for a in args):
        print(USAGE)
        return EXIT_OK
    if len(args) > 1:
        return _fail(f"monitor takes one RUN_DIR, got {len(args)} arguments: {' '.join(args)}")
    bag_view: Path | None = None
    if args:
        path = Path(args[0])
        from dloctl.bag.reader import is_bag

        if path.exists() and is_bag(path) and not is_run_dir(path):
            try:
                bag_view = path = _bag_as_run_dir(path)
            except DloctlError as err:
                return _fail(str(err))
        if not path.is_dir():
            return _fail(f"no such run directory: {path}")
    else:
        found = newest_run(Path("runs"))
        if found is None:
            return _fail("no runs under runs/ (no directory there holds a trace.jsonl or summary.json); "
                         "start one with `dloctl run` or give RUN_DIR")
        path = found
    app: App[None]
    if is_run_dir(path):
        app = MonitorApp(path)
    elif is_battery(path):
        from dloctl.tui.battery import BatteryApp

        app = BatteryApp(path)
    else:
        return _fail(f"{path} is neither a run directory (setup.json, trace.jsonl or summary.json) "
                     "nor a battery (a directory of run directories)")
    if not (sys.stdin.isatty() and sys.stdout.isatty()):  # a TUI on a pipe would draw escape codes and never end
        if bag_view is not None:
            shutil.rmtree(bag_view.parent, ignore_errors=True)
        return _fail("monitor needs a terminal on stdin and stdout (this is a pipe or a file); read the run with "
                     "`dloctl report`, `dloctl export` or the run directory's files instead")
    try:
        app.run()
    finally:
        if bag_view is not None:
            shutil.rmtree(bag_view.parent, ignore_errors=True)  # the temporary directory holding the view
    return EXIT_OK


def _bag_as_run_dir(bag: Path) -> Path:
    """A recorded bag shown as the run directory it records (a temporary copy of its config, setup,
    trace and summary: the monitor reads run directories). Raises DloctlError naming the file or topic."""
    from dloctl.bag.reader import as_run_dir, load_rows

    rec = load_rows(bag)
    view = Path(tempfile.mkdtemp(prefix="dloctl-monitor-"))
    try:
        return as_run_dir(rec, view / bag.name)
    except BaseException:
        shutil.rmtree(view, ignore_errors=True)
        raise
