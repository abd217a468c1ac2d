"""Terminal plots of a trial, drawn with :class:`~dloctl.tui.braille.BrailleCanvas`.

:class:`ErrorPlot`: error over time per control point, mean and max, log scale, tolerance line.
:class:`ShapePlot`: one orthogonal projection of the rod's current (markers), desired (target points
and target shape) and model (model control points) shapes, equal scale on both axes.
Both redraw only when :meth:`show` hands them a view and Textual asks for a frame.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from rich.text import Text
from textual.strip import Strip
from textual.widget import Widget

from dloctl.tui.braille import BrailleCanvas
from dloctl.tui.text import MAX_STYLE, MEAN_STYLE, point_style
from dloctl.tui.view import TrialView, num

__all__ = ["ErrorPlot", "ShapePlot", "column_envelope", "log_range"]

_GUTTER = 8  # y-axis labels
TOLERANCE_STYLE = "grey58"
CURRENT_STYLE, TARGET_STYLE, MODEL_STYLE, GRIPPER_STYLE = "bold yellow", "green3", "bold cyan", "bold magenta"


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
            console, base = self.app.console, self.rich_style
            self._strips = [Strip(list(line.render(console)), line.cell_len).apply_style(base)
                            for line in self.draw_lines(*size)]
            self._strips_for = size
        return self._strips[y] if y < len(self._strips) else Strip.blank(size[0], self.rich_style)


class ErrorPlot(_PlotWidget):
    """Error [mm] over simulated time [s] on a log scale."""

    DEFAULT_CSS = "ErrorPlot { height: 1fr; }"

    def draw_lines(self, w: int, h: int) -> list[Text]:
        view = self.view
        if view is None or len(view.time_s) == 0 or w <= _GUTTER + 4 or h < 4:
            return [Text("waiting for iterations ...", style="grey50")]
        canvas = BrailleCanvas(w - _GUTTER, h - 2)
        t = view.time_s.values
        t0, t1 = float(t[0]), float(max(t[-1], t[0] + 1e-9))
        tol = view.tolerance_mm
        layers = [(s.values, point_style(i)) for i, s in enumerate(view.point_mm)]
        layers += [(view.max_mm.values, MAX_STYLE), (view.mean_mm.values, MEAN_STYLE)]
        lo, hi = log_range([v for v, _ in layers], tol)
        l_lo, l_hi = math.log10(lo), math.log10(hi)

        def y_px(v: np.ndarray) -> np.ndarray:
            with np.errstate(divide="ignore", invalid="ignore"):
                lv = np.log10(np.where(v > 0, v, np.nan))
            return (lv - l_lo) / (l_hi - l_lo) * (canvas.px_height - 1)

        x = (t - t0) / (t1 - t0) * (canvas.px_width - 1)
        canvas.hline(float(y_px(np.array([tol]))[0]), TOLERANCE_STYLE)
        for values, style in layers:
            canvas.polyline(*column_envelope(x, y_px(values)), style)
        rows = canvas.rows()
        labels = {}
        for dec in range(round(l_lo), round(l_hi) + 1):
            row = canvas.height - 1 - int(round(float(y_px(np.array([10.0**dec]))[0]))) // 4
            labels[min(max(row, 0), canvas.height - 1)] = f"{10.0**dec:g}"
        lines = [Text(f"{labels.get(r, ''):>{_GUTTER - 1}} ", style="grey70") + rows[r] for r in range(canvas.height)]
        left, right = f"{t0:.2f} s", f"{t1:.2f} s"
        axis = " " * _GUTTER + left + right.rjust(canvas.width - len(left))
        lines.append(Text(axis, style="grey70", no_wrap=True, overflow="crop"))
        legend = Text(" " * _GUTTER, no_wrap=True, overflow="crop")
        for i in range(view.n_points):
            legend.append(f"─ p{i} ", point_style(i))
        legend.append("─ mean ", MEAN_STYLE)
        legend.append("─ max ", MAX_STYLE)
        legend.append(f"┄ tol {tol:g} mm", TOLERANCE_STYLE)
        lines.append(legend)
        return lines


def _points(value: Any) -> np.ndarray:
    """(n, 3) float array of a list of points, NaN for missing; (0, 3) when absent."""
    if not value:
        return np.empty((0, 3))
    return np.array([[num(c) for c in p[:3]] for p in value], dtype=float).reshape(-1, 3)


class ShapePlot(_PlotWidget):
    """The rod projected on the plane of two world axes (``axes``, e.g. ``"xz"``), in mm."""

    DEFAULT_CSS = "ShapePlot { height: 1fr; }"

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
        if self._bounds is not None:
            (lo0, lo1), (hi0, hi1) = self._bounds[0] * 1e3, self._bounds[1] * 1e3
            n0, n1 = self.axes_name[0], self.axes_name[1]
            self.border_subtitle = f"{n0} {lo0:.0f}..{hi0:.0f}  {n1} {lo1:.0f}..{hi1:.0f} mm"
        self.refresh()

    def shape_layers(self) -> list[tuple[str, np.ndarray]]:
        """(kind, points (n, 3) [m]) to draw, bottom layer first: desired shape and points, model
        control points, grippers (the held ends), measured markers."""
        view = self.view
        if view is None:
            return []
        r = view.latest or {}
        return [
            ("target_shape", _points(view.setup.get("target_shape"))),
            ("target", _points(view.setup.get("target"))),
            ("model", _points(view.model_points)),
            ("grippers", _points(r.get("grippers"))),
            ("markers", _points(r.get("markers"))),
        ]

    def bounds(self, layers: list[tuple[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) [m] of every finite point on the two axes; None when there is none."""
        pts = [p for _, p in layers if len(p)]
        if not pts:
            return None
        allp = np.vstack(pts)[:, list(self.axes)]
        allp = allp[np.all(np.isfinite(allp), axis=1)]
        return (allp.min(axis=0), allp.max(axis=0)) if allp.size else None

    def draw_lines(self, w: int, h: int) -> list[Text]:
        if self._bounds is None or w < 6 or h < 3:
            return [Text("waiting for the first frame ...", style="grey50")]
        canvas = BrailleCanvas(w, h - 1)
        a, b = self.axes
        lo, hi = self._bounds
        span = np.maximum(hi - lo, 1e-3) * 1.08  # [m], a margin so end points are not on the border
        # Braille pixels are close to square (a cell is ~1:2 and holds 2 x 4 dots): one scale for both.
        scale = min((canvas.px_width - 1) / span[0], (canvas.px_height - 1) / span[1])
        mid = (lo + hi) / 2
        centre = np.array([(canvas.px_width - 1) / 2, (canvas.px_height - 1) / 2])
        glyphs = {"target": ("○", TARGET_STYLE), "model": ("+", MODEL_STYLE), "grippers": ("■", GRIPPER_STYLE),
                  "markers": ("●", CURRENT_STYLE)}
        for kind, p in self._layers:
            if not len(p):
                continue
            q = (p[:, [a, b]] - mid) * scale + centre
            if kind in glyphs:
                ch, style = glyphs[kind]
                for xi, yi in q:
                    canvas.char(xi, yi, ch, style)
            else:
                canvas.polyline(q[:, 0], q[:, 1], TARGET_STYLE)
        legend = Text(no_wrap=True, overflow="crop")
        legend.append("● now ", CURRENT_STYLE)
        legend.append("○─ goal ", TARGET_STYLE)
        legend.append("+ model ", MODEL_STYLE)
        legend.append("■ gripper", GRIPPER_STYLE)
        return [*canvas.rows(), legend]
