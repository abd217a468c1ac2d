"""``dloctl monitor runs/<sweep>``: a table of a battery's trials, updated as they run and finish,
with the selected trial's error curves."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.coordinate import Coordinate
from textual.widgets import DataTable, Footer, Static

from dloctl.tui.follow import TraceFollower, battery_trials
from dloctl.tui.help import HelpScreen
from dloctl.tui.plots import ErrorPlot
from dloctl.tui.runstatus import DIED, MONITOR_HELP, died_detail, display_path, run_status
from dloctl.tui.text import STATE_STYLES, errors_text, fmt, status_text
from dloctl.tui.view import TrialView

__all__ = ["BatteryApp", "trial_row", "COLUMNS"]

COLUMNS = ("trial", "status", "mean [mm]", "max [mm]", "iterations", "reason")
BATTERY_POLL_PERIOD_S = 0.5  # many files to look at; trials last seconds to minutes
# states the run view does not have (dloctl.tui.text.STATE_STYLES has the others)
EXTRA_STYLES = {"interrupted": "bold yellow", DIED: "bold red"}


def trial_row(follower: TraceFollower) -> tuple[str, str, str, str, str, str]:
    """One table row: the summary of a finished (or interrupted) trial, else the last iteration written
    so far, as ``running`` or, when the trial's owning process is gone, ``died``."""
    s = follower.summary
    if s is not None:
        return (follower.run_dir.name, s.status.replace("_", " "), fmt(s.final_mean_error_mm), fmt(s.final_max_error_mm),
                str(s.iterations), s.reason)
    owner = follower.owner()
    dead = owner is not None and not owner.alive
    r = follower.last_row
    if r is None:
        if dead:
            return follower.run_dir.name, DIED, "-", "-", "0", died_detail(owner.pid)  # type: ignore[union-attr]  # dead: not None
        return follower.run_dir.name, "waiting", "-", "-", "0", ""
    held = r.hold_reason or ""
    detail = died_detail(owner.pid) if dead else f"holding: {held}" if held else ""  # type: ignore[union-attr]  # dead: not None
    return (follower.run_dir.name, DIED if dead else "running", fmt(r.mean_error_mm), fmt(r.max_error_mm),
            str(r.iteration + 1), detail)


def _natural_key(name: Any) -> list[Any]:
    """trial_2 before trial_10."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", str(name))]


class BatteryApp(App[None]):
    BINDINGS = [Binding("q", "quit", "quit"), Binding("question_mark", "help", "keys")]
    ENABLE_COMMAND_PALETTE = False
    CSS = """
    #title { height: 1; padding: 0 1; background: $primary-background; }
    #trials { height: 2fr; }
    #selected { height: 3fr; }
    .panel { border: round $primary-darken-1; border-title-color: $text-accent; padding: 0 1; }
    #sel-plot { width: 1fr; }
    #sel-errors { width: 40; }
    #sel-status { height: 1; padding: 0 1; }
    """

    def __init__(self, battery_dir: Path, clock: Callable[[], float] = time.time,
                 poll_period_s: float = BATTERY_POLL_PERIOD_S) -> None:
        super().__init__()
        self.battery_dir = Path(battery_dir)
        self.clock = clock
        self.poll_period_s = poll_period_s
        self.trials: dict[str, TraceFollower] = {}
        self._rows: dict[str, tuple[str, ...]] = {}
        self.selected: str | None = None
        self.sel_follower: TraceFollower | None = None
        self.sel_view = TrialView()

    def compose(self) -> ComposeResult:
        yield Static("dloctl monitor", id="title")
        yield DataTable(id="trials", cursor_type="row", zebra_stripes=True)
        with Horizontal(id="selected"):
            plot = ErrorPlot(id="sel-plot", classes="panel")
            plot.border_title = "selected trial: error per control point [mm, log]"
            yield plot
            errors = Static(id="sel-errors", classes="panel")
            errors.border_title = "current error"
            yield errors
        yield Static(id="sel-status")
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one(DataTable)
        for col in COLUMNS:
            table.add_column(col, key=col)
        self.poll()
        self.set_interval(self.poll_period_s, self.poll)

    # ------------------------------------------------------------------ polling
    def poll(self) -> None:
        tables = self.query(DataTable)
        if not tables:  # the interval fired while the screen is torn down (quitting): nothing to update
            return
        table = tables.first()
        added = False
        for path in battery_trials(self.battery_dir):
            if path.name not in self.trials:
                self.trials[path.name] = TraceFollower(path)
                added = True
        for name, follower in self.trials.items():
            if follower.refresh_summary() is None:
                follower.poll(parse=False)
            row = trial_row(follower)
            if name not in self._rows:
                table.add_row(*self._cells(row), key=name)
            elif row != self._rows[name]:
                for col, old, new in zip(COLUMNS, self._rows[name], row, strict=True):
                    if old != new:
                        table.update_cell(name, col, self._cell(col, new))
            self._rows[name] = row
        if added:
            table.sort("trial", key=_natural_key)
        if self.selected is None and self.trials:
            first = table.coordinate_to_cell_key(Coordinate(table.cursor_row, 0)).row_key.value
            self.select(str(first))
        self._poll_selected()
        self._title()

    def _cell(self, col: str, value: str) -> Any:
        if col == "status":
            return Text(value, style=STATE_STYLES.get(value, EXTRA_STYLES.get(value, "")))
        return value

    def _cells(self, row: tuple[str, ...]) -> list[Any]:
        return [self._cell(c, v) for c, v in zip(COLUMNS, row, strict=True)]

    def _title(self) -> None:
        statuses = [r[1] for r in self._rows.values()]
        done = [s for s in statuses if s not in ("running", "waiting")]
        counts = ", ".join(f"{statuses.count(s)} {s}" for s in sorted(set(done)))
        text = (f"dloctl monitor  battery {display_path(self.battery_dir)}: {len(statuses)} trials, "
                f"{len(done)} finished" + (f" ({counts})" if counts else "")
                + f", {statuses.count('running')} running")
        self.query_one("#title", Static).update(text)

    # ------------------------------------------------------------------ selection
    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        if event.row_key.value is not None and event.row_key.value != self.selected:
            self.select(str(event.row_key.value))

    def select(self, name: str) -> None:
        self.selected = name
        self.sel_follower = TraceFollower(self.trials[name].run_dir)
        self.sel_view = TrialView()
        self._poll_selected(force=True)

    def _poll_selected(self, force: bool = False) -> None:
        f, view = self.sel_follower, self.sel_view
        if f is None:
            return
        had_setup = f.setup is not None
        rows = f.poll()
        for row in rows:
            view.add(row)
        if f.setup is not None and not had_setup:
            view.start(f.setup, f.timeout_s)
        if f.summary is not None and not view.finished:
            view.end(f.summary)
            force = True
        state, detail = run_status(view, f, self.clock())
        if rows or force or detail:
            self.query_one(ErrorPlot).show(view)
            self.query_one("#sel-errors", Static).update(errors_text(view))
            status = status_text(view, state, detail)
            status.append(f"   {self.selected}", "grey70")
            self.query_one("#sel-status", Static).update(status)
        self.query_one(ErrorPlot).border_subtitle = (
            f"{self.selected}: {f.setup.object} seed {f.setup.seed}" if f.setup is not None else str(self.selected))

    def action_help(self) -> None:
        self.push_screen(HelpScreen(MONITOR_HELP))
