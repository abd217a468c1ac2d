"""The trial dashboard: every panel of one trial, laid out once, refreshed from a ``TrialView``.

Used by the live app and by the monitor. ``show`` hands the view to every panel, plots and numbers
alike, so the screen never shows curves older than the numbers beside them; the callers call it at
most every refresh period (the live app 10 Hz, the monitor 5 Hz). A plot redraw costs ~15 ms (a 110 x
20 cell error plot of 950 samples, this machine), most of it turning braille rows into segments.
"""

from __future__ import annotations

from typing import Any

from rich.text import Text
from textual import events
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.widgets import Static

from dloctl.tui.plots import ErrorPlot, ShapePlot
from dloctl.tui.text import PANELS_HELP, errors_text, grippers_text, jacobian_line, period_lines, stability_text, status_text, timing_text
from dloctl.tui.view import TrialView

__all__ = ["TrialDashboard", "HELP_TEXT", "title_of", "PLOTS_MIN_SIZE", "SIDE_WIDTH", "side_lines"]

SIDE_WIDTH = 44  # cells: the text panels' column (40 of text, border, padding, a 1-cell scrollbar)
# the plots' column needs this much of the dashboard (cells); below it the text panels take the whole
# width and a notice says what the plots need
PLOTS_MIN_SIZE = (SIDE_WIDTH + 36, 17)


def side_lines(view: TrialView, compact: bool) -> int:
    """Rows the four text panels take (borders included), full or ``compact``."""
    arms = (len(view.record.grippers or []) if view.record is not None else 0) or ((view.setup.arms if view.setup is not None else 0) or 2)
    errors = view.n_points + 4
    timing = 1 + len(period_lines(view)) + (3 if compact else 6)
    stability = 5 + (jacobian_line(view) is not None)
    grippers = arms * (2 if compact else 3)
    return errors + timing + stability + grippers + 4 * 2


HELP_TEXT = """\
 space   pause / resume (the arms hold while paused)
 s       safe stop: the arms stop, the trial ends
 + / -   gain K up / down one step, within its bounds
 q       quit (after a safe stop if the trial runs)
 r       recover the arms' errors after the trial
         ended (a Franka reflex); asks y / n
 ctrl+c  interrupt: the arms stop, the trial ends
         "interrupted", then quit
 ?       this help

Keys only send requests to the loop; the safety
supervisor still filters every command to the arms.
The footer offers space, s, + and - only while the
trial runs.

""" + PANELS_HELP


def title_of(view: TrialView, where: str = "") -> str:
    """The dashboard's title: object / task and seed of the trial, ``?`` before its setup is known."""
    s = view.setup
    head = f"dloctl  {s.object} / {s.task}  seed {s.seed}" if s is not None else "dloctl  ? / ?  seed ?"
    return head + (f"   {where}" if where else "")


class TrialDashboard(Vertical):
    """Error curves and two shape projections on the left; current errors, rates and timing,
    stability, grippers on the right (a column that scrolls when the terminal is too short for it, the
    panels in their compact form first); the status line. Below :data:`PLOTS_MIN_SIZE` the plots are
    replaced by a line saying what they need. Every panel is redrawn on every :meth:`show`, so the
    plots never lag the numbers beside them."""

    DEFAULT_CSS = f"""
    TrialDashboard {{ height: 1fr; }}
    TrialDashboard #main {{ height: 1fr; }}
    TrialDashboard #plots {{ width: 1fr; }}
    TrialDashboard #shapes {{ height: 1fr; }}
    TrialDashboard .panel {{ border: round $primary-darken-1; border-title-color: $text-accent; padding: 0 1; }}
    TrialDashboard #error-plot {{ height: 1fr; }}
    TrialDashboard #side {{ width: {SIDE_WIDTH}; scrollbar-size-vertical: 1; }}
    TrialDashboard #side Static {{ height: auto; }}
    TrialDashboard #shape-xz, TrialDashboard #shape-xy {{ width: 1fr; }}
    TrialDashboard #too-small {{ display: none; height: auto; padding: 0 1; color: $warning; }}
    TrialDashboard.narrow #plots {{ display: none; }}
    TrialDashboard.narrow #side {{ width: 1fr; }}
    TrialDashboard.narrow #too-small {{ display: block; }}
    TrialDashboard #status {{ height: auto; max-height: 3; padding: 0 1; }}
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._lines: dict[str, int] = {}
        self.view: TrialView | None = None
        self.compact = False
        self._width = 0  # cells, as of the last resize
        self._override: tuple[str | None, str | None] = (None, None)  # the last state/detail given to show

    def compose(self) -> ComposeResult:
        yield Static(id="too-small")
        with Horizontal(id="main"):
            with Vertical(id="plots"):
                yield self._panel(ErrorPlot(id="error-plot"), "error per control point [mm, log] over time [s]")
                with Horizontal(id="shapes"):
                    yield self._panel(ShapePlot("xz", id="shape-xz"), "shape x-z [mm]")
                    yield self._panel(ShapePlot("xy", id="shape-xy"), "shape x-y [mm]")
            with VerticalScroll(id="side"):
                yield self._panel(Static(id="errors"), "current error")
                yield self._panel(Static(id="timing"), "rates and timing")
                yield self._panel(Static(id="stability"), "stability monitor")
                yield self._panel(Static(id="grippers"), "grippers and commanded speeds")
        yield Static(id="status")

    @staticmethod
    def _panel(widget: Any, title: str) -> Any:
        widget.add_class("panel")
        widget.border_title = title
        return widget

    def on_resize(self, event: events.Resize) -> None:
        self._width = event.size.width
        self._lines.clear()  # every panel is laid out again at the new size
        self._fit(event.size.width, event.size.height)
        if self.view is not None:
            self.show(self.view, *self._override)

    def _fit(self, width: int, height: int) -> None:
        """Choose the layout for a dashboard of ``width`` x ``height`` cells."""
        narrow = width < PLOTS_MIN_SIZE[0] or height < PLOTS_MIN_SIZE[1]
        self.set_class(narrow, "narrow")
        if narrow:
            self.query_one("#too-small", Static).update(
                f"the plots need a terminal of at least {PLOTS_MIN_SIZE[0]}x{PLOTS_MIN_SIZE[1] + 2} cells "
                f"(this one: {self.app.size.width}x{self.app.size.height}); the panels below scroll")

    def show(self, view: TrialView, state: str | None = None, detail: str | None = None, force: bool = False) -> None:
        """Hand ``view`` to every panel, plots included (``force`` is accepted for callers that ask for
        an immediate redraw: every call is one); ``state``/``detail`` override the status line's."""
        first = self.view is None
        self.view, self._override = view, (state, detail)
        if first and self.size.width:
            self._width = self._width or self.size.width
            self._fit(self.size.width, self.size.height)
        self.compact = self.size.height - 1 < side_lines(view, compact=False)  # the status line takes a row
        self.query_one("#error-plot", ErrorPlot).show(view)
        self.query_one("#shape-xz", ShapePlot).show(view)
        self.query_one("#shape-xy", ShapePlot).show(view)
        self._update("#errors", errors_text(view))
        self._update("#timing", timing_text(view, self.compact))
        self._update("#stability", stability_text(view))
        self._update("#grippers", grippers_text(view, self.compact))
        self._update("#status", status_text(view, state, detail))

    @property
    def plots_pending(self) -> bool:
        """False: the plots are redrawn with the numbers on every :meth:`show` (kept for callers that
        waited for a deferred redraw)."""
        return False

    def _update(self, selector: str, text: Text) -> None:
        # A relayout repaints the whole screen; only ask for one when the panel's height changes: its
        # rows, counting those a line wraps to (the status line wraps on a narrow terminal)
        widget = self.query_one(selector, Static)
        # the status line spans the dashboard (less its padding); its own region may still be the size it
        # had before a resize that is being laid out
        width = max(self._width - 2 if selector == "#status" else widget.content_region.width, 1)
        rows = sum(max(1, -(-line.cell_len // width)) for line in text.split("\n"))
        relayout = self._lines.get(selector) != rows
        self._lines[selector] = rows
        widget.update(text, layout=relayout)
