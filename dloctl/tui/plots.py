"""Terminal plots of a trial, drawn with :class:`~dloctl.tui.braille.BrailleCanvas`.

:class:`ErrorPlot`: error over time per control point, mean and max, log scale, tolerance line, the
pauses shaded.
:class:`ShapePlot`: one orthogonal projection of the rod: measured markers and goal points (each in its
error curve's colour), the goal shape, the model's rod at Γ̂0 and, in simulation, the true rod (drawn
over the model's, sharing the cells where they coincide), equal scale on both axes.
Both redraw only when :meth:`show` hands them a view and Textual asks for a frame.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
from rich.segment import Segment
from rich.style import Style
from rich.text import Text
from textual.strip import Strip
from textual.widget import Widget

from dloctl.tui.braille import BrailleCanvas
from dloctl.tui.text import MAX_STYLE, MEAN_STYLE, point_style
from dloctl.tui.view import TrialView, num

__all__ = ["ErrorPlot", "ShapePlot", "column_envelope", "log_range", "wrap_legend", "too_small", "text_segments",
           "SHAPE_LAYERS"]

_GUTTER = 8  # y-axis labels
TOLERANCE_STYLE = "grey58"
# the goal shape is grey, not a colour of POINT_STYLES: the markers and goal points have those
TARGET_STYLE, MODEL_STYLE, GRIPPER_STYLE, TRUE_STYLE = "grey50", "bold cyan", "bold magenta", "grey85"
PAUSE_SHADE = "grey23"  # background of the error plot's cell columns during a pause


def log_range(values: list[np.ndarray], tolerance: float) -> tuple[float, float]:
    """Whole decades [mm] covering the finite positive ``values`` and the tolerance."""
    finite = [v[np.isfinite(v) & (v > 0)] for v in values]
    allv = np.concatenate(finite) if finite else np.empty(0)
    lo = min(float(allv.min()) if allv.size else tolerance, tolerance / 2)
    hi = max(float(allv.max()) if allv.size else tolerance * 10, tolerance * 2)
    lo_dec, hi_dec = math.floor(math.log10(max(lo, 1e-4))), math.ceil(math.log10(hi))
    return 10.0**lo_dec, 10.0 ** max(hi_dec, lo_dec + 1)


def column_envelope(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a time-ordered pixel series to first, min, max, last per pixel column.

    Drawing a polyline through these (at most 4 per column, whatever the number of iterations) covers
    every sample's pixel and keeps the line continuous; NaN samples are dropped.
    """
    ok = np.isfinite(py) & np.isfinite(px)
    px, py = np.round(px[ok]).astype(np.int64), py[ok]
    if px.size == 0:
        return np.empty(0), np.empty(0)
    cols, first = np.unique(px, return_index=True)
    last = np.r_[first[1:], px.size] - 1
    lo = np.minimum.reduceat(py, first)
    hi = np.maximum.reduceat(py, first)
    xs = np.repeat(cols, 4).astype(float)
    ys = np.stack([py[first], lo, hi, py[last]], axis=1).ravel()
    return xs, ys


@lru_cache(maxsize=256)
def _style(name: str) -> Style:
    return Style.parse(name) if name else Style.null()


def text_segments(text: Text) -> list[Segment]:
    """The segments of a one-line ``Text`` whose spans do not overlap (what the plots build): the same
    as ``Text.render`` for such text, without its general (and, for dense braille, slow) span merging."""
    plain = text.plain
    base = text.style if isinstance(text.style, Style) else _style(str(text.style))
    out: list[Segment] = []
    pos = 0
    for sp in sorted(text.spans, key=lambda sp: sp.start):
        if sp.start > pos:
            out.append(Segment(plain[pos:sp.start], base))
        style = sp.style if isinstance(sp.style, Style) else _style(str(sp.style))
        if sp.end > max(pos, sp.start):
            out.append(Segment(plain[max(pos, sp.start):sp.end], base + style))
        pos = max(pos, sp.end)
    if pos < len(plain):
        out.append(Segment(plain[pos:], base))
    return out


class _PlotWidget(Widget):
    """A plot drawn once per :meth:`show` (or resize) into cached strips (Textual's line API: no
    per-frame conversion of styled text, which a 10 Hz refresh of dense braille would pay for)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.view: TrialView | None = None
        self._strips: list[Strip] | None = None
        self._strips_for: tuple[int, int] | None = None

    def show(self, view: TrialView) -> None:
        self.view = view
        self._strips = None
        self.refresh()

    def draw_lines(self, width: int, height: int) -> list[Text]:
        raise NotImplementedError

    def render(self) -> Text:
        """The plot as text (what :meth:`render_line` paints), for tests and debugging."""
        return Text("\n").join(self.draw_lines(self.content_size.width, self.content_size.height))

    def render_line(self, y: int) -> Strip:
        size = (self.content_size.width, self.content_size.height)
        if self._strips is None or self._strips_for != size:
            base = self.rich_style
            self._strips = [Strip(text_segments(line), line.cell_len).apply_style(base) for line in self.draw_lines(*size)]
            self._strips_for = size
        return self._strips[y] if y < len(self._strips) else Strip.blank(size[0], self.rich_style)


def wrap_legend(items: list[tuple[str | Text, str]], width: int, indent: int = 0) -> list[Text]:
    """Legend entries (text, style) on as many lines of ``width`` cells as they need, never cut; a
    ``Text`` entry keeps its own styles."""
    lines: list[Text] = []
    line = Text(" " * indent, no_wrap=True, overflow="crop")
    for text, style in items:
        if line.cell_len > indent and line.cell_len + len(text) > width:
            lines.append(line)
            line = Text(" " * indent, no_wrap=True, overflow="crop")
        if isinstance(text, Text):
            line.append_text(text)
            line.append(" ")
        else:
            line.append(text + " ", style)
    lines.append(line)
    return lines


def too_small(what: str, need: tuple[int, int], have: tuple[int, int]) -> list[Text]:
    """What a plot shows instead of itself when its area is below the size it needs."""
    return [Text(f"{what} needs {need[0]}x{need[1]} cells, has {have[0]}x{have[1]}: enlarge the terminal",
                 style="yellow")]


class ErrorPlot(_PlotWidget):
    """Error [mm] over the loop's time [s] on a log scale: one curve per control point, the mean, the
    max (dotted, over the worst point's curve, which shows between its dots) and the tolerance; the
    cell columns of a pause shaded (at least one: a pause freezes simulated time)."""

    DEFAULT_CSS = "ErrorPlot { height: 1fr; }"
    MIN_SIZE = (_GUTTER + 16, 6)  # cells: the gutter, 16 columns of curve, 3 rows of it, axis, legend

    def legend_items(self, view: TrialView) -> list[tuple[str | Text, str]]:
        items = [(f"─ p{i}", point_style(i)) for i in range(view.n_points)]
        paused = [(Text.assemble(("█", PAUSE_SHADE), (" paused", "grey70")), "")] if view.pauses.intervals else []
        return [*items, ("─ mean", MEAN_STYLE), ("┄ max", MAX_STYLE), (f"┄ tol {view.tolerance_mm:g} mm", TOLERANCE_STYLE),
                *paused]

    def draw_lines(self, w: int, h: int) -> list[Text]:
        view = self.view
        if view is None or len(view.time_s) == 0:
            return [Text("waiting for iterations ...", style="grey50")]
        legend = wrap_legend(self.legend_items(view), w, _GUTTER if w > 2 * _GUTTER + 20 else 0)
        if w < self.MIN_SIZE[0] or h < self.MIN_SIZE[1] + len(legend) - 1:
            return too_small("the error plot", (self.MIN_SIZE[0], self.MIN_SIZE[1] + len(legend) - 1), (w, h))
        canvas = BrailleCanvas(w - _GUTTER, h - 1 - len(legend))
        t = view.time_s.values
        t0, t1 = float(t[0]), float(max(t[-1], t[0] + 1e-9))
        tol = view.tolerance_mm
        points = [(s.values, point_style(i)) for i, s in enumerate(view.point_mm)]
        lo, hi = log_range([v for v, _ in points] + [view.max_mm.values, view.mean_mm.values], tol)
        l_lo, l_hi = math.log10(lo), math.log10(hi)

        def y_px(v: np.ndarray) -> np.ndarray:
            with np.errstate(divide="ignore", invalid="ignore"):
                lv = np.log10(np.where(v > 0, v, np.nan))
            return (lv - l_lo) / (l_hi - l_lo) * (canvas.px_height - 1)

        x = (t - t0) / (t1 - t0) * (canvas.px_width - 1)
        for start, end in view.pauses.intervals:
            cols = np.round((np.array([start, end]) - t0) / (t1 - t0) * (canvas.px_width - 1)) // 2
            canvas.shade(int(cols[0]), int(cols[1]), PAUSE_SHADE)
        canvas.hline(float(y_px(np.array([tol]))[0]), TOLERANCE_STYLE)
        # the mean first: it lies between the points' curves, which stay visible where it meets them
        for values, style in [(view.mean_mm.values, MEAN_STYLE), *points]:
            canvas.polyline(*column_envelope(x, y_px(values)), style)
        # max is the worst point's curve: drawn as dots in every third cell column, so the point's own
        # colour shows in the two columns between (a cell has one colour)
        mx, my = column_envelope(x, y_px(view.max_mm.values))
        keep = (np.round(mx).astype(np.int64) // 2) % 3 == 0
        canvas.points(np.round(mx[keep]), np.round(my[keep]), MAX_STYLE)
        rows = canvas.rows()
        labels: dict[int, str] = {}
        for dec in range(round(l_lo), round(l_hi) + 1):
            row = canvas.height - 1 - int(round(float(y_px(np.array([10.0**dec]))[0]))) // 4
            labels[min(max(row, 0), canvas.height - 1)] = f"{10.0**dec:g}"
        top = f"{labels[0]} mm" if 0 in labels else "mm"  # the unit, on the top row
        labels[0] = top if len(top) < _GUTTER else labels[0]
        lines = [Text(f"{labels.get(r, ''):>{_GUTTER - 1}} ", style="grey70") + rows[r] for r in range(canvas.height)]
        left, right = f"{t0:.2f} s", f"{t1:.2f} s"
        if len(left) + len(right) + 3 <= canvas.width:
            axis = left + f"time {right}".rjust(canvas.width - len(left)) if canvas.width >= len(left) + len(right) + 8 \
                else left + right.rjust(canvas.width - len(left))
        else:
            axis = f"{t0:.1f}..{t1:.1f} s"
        lines.append(Text(" " * _GUTTER + axis, style="grey70", no_wrap=True, overflow="crop"))
        return [*lines, *legend]


def _points(value: Any) -> np.ndarray:
    """(n, 3) float array of a list of points, NaN for missing; (0, 3) when absent."""
    if not value:
        return np.empty((0, 3))
    return np.array([[num(c) for c in p[:3]] for p in value], dtype=float).reshape(-1, 3)


# what each layer of a shape plot is: (glyph or None for a line, style, legend text, short legend text for
# a narrow plot), bottom layer first
# a point layer of style POINTS draws point i in point_style(i), the colour of its error curve
POINTS = "points"
SHAPE_LAYERS: dict[str, tuple[str | None, str, str, str]] = {
    "target_shape": (None, TARGET_STYLE, "┄ goal shape", "┄ goal"),
    "model_shape": (None, MODEL_STYLE, "─ model rod at Γ̂0", "─ model"),
    "true_shape": (None, TRUE_STYLE, "─ true rod (sim)", "─ true rod"),
    "target": ("○", POINTS, "goal points", "goal pts"),
    "model": ("+", MODEL_STYLE, "+ model points", "+ model pts"),
    "grippers": ("■", GRIPPER_STYLE, "■ grippers", "■ grippers"),
    "markers": ("●", POINTS, "markers (measured)", "markers"),
}


def _legend_entry(kind: str, n: int, short: bool) -> tuple[str | Text, str]:
    """A layer's legend entry; a point layer's glyph repeated in its points' colours (at most 4)."""
    glyph, style, text, short_text = SHAPE_LAYERS[kind]
    name = short_text if short else text
    if style != POINTS:
        return name, style
    glyphs = Text.assemble(*[(str(glyph), point_style(i)) for i in range(max(min(n, 4), 1))])
    return glyphs + Text(" " + name), ""


class ShapePlot(_PlotWidget):
    """The rod projected on the plane of two world axes (``axes``, e.g. ``"xz"``), equal scale, in mm:
    the goal (shape and marker points), the model's rod at Γ̂0 (or, in a trace that does not carry it,
    the model's control points), the true rod in simulation over it, the grippers and the measured
    markers; markers and goal points in the colours of their error curves.
    The legend names only what is drawn; the axis ranges [mm] are written under it."""

    DEFAULT_CSS = "ShapePlot { height: 1fr; }"
    MIN_SIZE = (16, 6)  # cells: enough for a rod to be told from its markers, plus legend and ranges

    def __init__(self, axes: str, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.axes = (("xyz".index(axes[0])), ("xyz".index(axes[1])))
        self.axes_name = axes
        self._layers: list[tuple[str, np.ndarray]] = []
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None

    def show(self, view: TrialView) -> None:
        self.view = view
        self._strips = None
        self._layers = self.shape_layers()
        self._bounds = self.bounds(self._layers)
        self.refresh()

    def ranges_text(self) -> str:
        """``x -22..308 mm  z -161..15 mm``: the drawn area's extent on both axes."""
        if self._bounds is None:
            return ""
        (lo0, lo1), (hi0, hi1) = self._bounds[0] * 1e3, self._bounds[1] * 1e3
        n0, n1 = self.axes_name[0], self.axes_name[1]
        return f"{n0} {lo0:.0f}..{hi0:.0f} mm  {n1} {lo1:.0f}..{hi1:.0f} mm"

    def shape_layers(self) -> list[tuple[str, np.ndarray]]:
        """(kind, points (n, 3) [m]) to draw, bottom layer first (kinds: :data:`SHAPE_LAYERS`); the
        model's control points only when the model's rod is not known."""
        view = self.view
        if view is None:
            return []
        r, setup = view.record, view.setup  # the latest record (None before the first) and the setup (None before it)
        model_shape = _points(view.model_shape)
        layers = [
            ("target_shape", _points(setup.target_shape if setup is not None else None)),
            ("model_shape", model_shape),
            ("true_shape", _points(view.true_shape)),
            ("target", _points(setup.target if setup is not None else None)),
            ("model", np.empty((0, 3)) if len(model_shape) else _points(view.model_points)),
            ("grippers", _points(r.grippers if r is not None else None)),
            ("markers", _points(r.markers if r is not None else None)),
        ]
        return [(k, p) for k, p in layers if len(p)]

    def bounds(self, layers: list[tuple[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) [m] of every finite point on the two axes; None when there is none."""
        pts = [p for _, p in layers if len(p)]
        if not pts:
            return None
        allp = np.vstack(pts)[:, list(self.axes)]
        allp = allp[np.all(np.isfinite(allp), axis=1)]
        return (allp.min(axis=0), allp.max(axis=0)) if allp.size else None

    def draw_lines(self, w: int, h: int) -> list[Text]:
        if self._bounds is None:
            return [Text("waiting for the first frame ...", style="grey50")]
        names = [_legend_entry(k, len(p), w < 44) for k, p in reversed(self._layers)]
        legend = wrap_legend(names, w)
        legend += wrap_legend([(r, "grey70") for r in self.ranges_text().split("  ")], w)
        need = (self.MIN_SIZE[0], self.MIN_SIZE[1] + len(legend) - 1)
        if w < need[0] or h < need[1]:
            return too_small("the shape plot", need, (w, h))
        canvas = BrailleCanvas(w, h - len(legend))
        a, b = self.axes
        lo, hi = self._bounds
        span = np.maximum(hi - lo, 1e-3) * 1.08  # [m], a margin so end points are not on the border
        # Braille pixels are close to square (a cell is ~1:2 and holds 2 x 4 dots): one scale for both.
        scale = min((canvas.px_width - 1) / span[0], (canvas.px_height - 1) / span[1])
        mid = (lo + hi) / 2
        centre = np.array([(canvas.px_width - 1) / 2, (canvas.px_height - 1) / 2])
        for kind, p in self._layers:
            q = (p[:, [a, b]] - mid) * scale + centre
            glyph, style = SHAPE_LAYERS[kind][:2]
            if glyph is None:
                if kind == "target_shape":  # dotted: every other pixel of the polyline
                    canvas.polyline(q[:, 0], q[:, 1], style, every=2)
                elif kind == "true_shape":  # over the model's rod, which still shows where they coincide
                    canvas.polyline_over(q[:, 0], q[:, 1], style, MODEL_STYLE)
                else:
                    canvas.polyline(q[:, 0], q[:, 1], style)
            else:
                for i, (xi, yi) in enumerate(q):
                    canvas.char(xi, yi, glyph, point_style(i) if style == POINTS else style)
        return [*canvas.rows(), *legend]
