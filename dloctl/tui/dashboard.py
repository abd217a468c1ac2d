"""The trial dashboard: every panel of one trial, laid out once, refreshed from a ``TrialView``.

Used by the live app and by the monitor. ``show`` only hands the view to the panels; Textual repaints
them on its next frame, so calling it more often than the screen refreshes costs little.
"""

from __future__ import annotations

import math
import time
from typing import Any

from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.timer import Timer
from textual.widgets import Static

from dloctl.tui.plots import ErrorPlot, ShapePlot
from dloctl.tui.text import errors_text, grippers_text, stability_text, status_text, timing_text
from dloctl.tui.view import TrialView

__all__ = ["TrialDashboard", "HELP_TEXT", "title_of", "PLOT_PERIOD_S"]

# Redrawing the braille plots is most of a frame's cost (Textual composes every styled cell); at 4 Hz
# they still move smoothly enough to steer by, and a free-running simulated loop sharing the GIL with
# the UI keeps more of its speed.
PLOT_PERIOD_S = 0.25

HELP_TEXT = """\
 space   pause / resume (the arms hold while paused)
 s       safe stop: the loop stops the arms and ends the trial
 + / -   gain K up / down one step, within its configured bounds
 q       quit (after a safe stop, if the trial is still running)
 ctrl+c  interrupt: the loop stops the arms, the trial ends
         "interrupted", then quit
 ?       this help

The TUI only sends requests to the loop; the safety supervisor
still filters every command the arms receive."""


def title_of(view: TrialView, where: str = "") -> str:
    s = view.setup
    head = f"dloctl  {s.get('object', '?')} / {s.get('task', '?')}  seed {s.get('seed', '?')}"
    return head + (f"   {where}" if where else "")


class TrialDashboard(Vertical):
    """Error curves, current errors, timing, σ_min, grippers, two shape projections, status line."""

    DEFAULT_CSS = """
    TrialDashboard { height: 1fr; }
    TrialDashboard .row { height: 1fr; }
    TrialDashboard .panel { border: round $primary-darken-1; border-title-color: $text-accent; padding: 0 1; }
    TrialDashboard #error-plot { width: 1fr; }
    TrialDashboard .side { width: 40; }
    TrialDashboard .side Static { height: auto; }
    TrialDashboard #shape-xz, TrialDashboard #shape-xy { width: 1fr; }
    TrialDashboard #status { height: 1; padding: 0 1; }
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._lines: dict[str, int] = {}
        self._plotted = -math.inf
        self._plot_timer: Timer | None = None

    def compose(self) -> ComposeResult:
        with Horizontal(classes="row"):
            yield self._panel(ErrorPlot(id="error-plot"), "error per control point [mm, log]")
            with Vertical(classes="side"):
                yield self._panel(Static(id="errors"), "current error")
                yield self._panel(Static(id="timing"), "rates and timing")
        with Horizontal(classes="row"):
            yield self._panel(ShapePlot("xz", id="shape-xz"), "shape x-z")
            yield self._panel(ShapePlot("xy", id="shape-xy"), "shape x-y")
            with Vertical(classes="side"):
                yield self._panel(Static(id="stability"), "stability monitor")
                yield self._panel(Static(id="grippers"), "grippers and commanded speeds")
        yield Static(id="status")

    @staticmethod
    def _panel(widget: Any, title: str) -> Any:
        widget.add_class("panel")
        widget.border_title = title
        return widget

    def show(self, view: TrialView, state: str | None = None, detail: str | None = None, force: bool = False) -> None:
        """Hand ``view`` to every panel; ``state``/``detail`` override the status line's. The plots,
        most of a frame's cost, redraw at most every ``PLOT_PERIOD_S`` unless ``force``; a skipped
        redraw is made at the end of that period, so they never stay behind the numbers."""
        wait = self._plotted + PLOT_PERIOD_S - time.monotonic()
        if force or wait <= 0:
            self._plot(view)
        elif self._plot_timer is None:
            self._plot_timer = self.set_timer(wait, lambda: self._plot(view))
        self._update("#errors", errors_text(view))
        self._update("#timing", timing_text(view))
        self._update("#stability", stability_text(view))
        self._update("#grippers", grippers_text(view))
        self._update("#status", status_text(view, state, detail))

    @property
    def plots_pending(self) -> bool:
        """A plot redraw is waiting for its period to end."""
        return self._plot_timer is not None

    def _plot(self, view: TrialView) -> None:
        if self._plot_timer is not None:
            self._plot_timer.stop()
            self._plot_timer = None
        self._plotted = time.monotonic()
        self.query_one("#error-plot", ErrorPlot).show(view)
        self.query_one("#shape-xz", ShapePlot).show(view)
        self.query_one("#shape-xy", ShapePlot).show(view)

    def _update(self, selector: str, text: Text) -> None:
        # A relayout repaints the whole screen; only ask for one when the panel's height changes.
        lines = len(text.plain.splitlines())
        relayout = self._lines.get(selector) != lines
        self._lines[selector] = lines
        self.query_one(selector, Static).update(text, layout=relayout)
