"""A braille-dot canvas: 2 x 4 dots per terminal cell, one colour per cell, rendered to Rich text.

Pixel coordinates: x to the right, y **up** (row 0 is the bottom), so plots map data to pixels without
flipping. A cell's colour is the last one drawn into it: draw the least important layer first. Cell
columns can be shaded (a background colour behind whatever is drawn in them).
"""

from __future__ import annotations

import numpy as np
from rich.text import Span, Text

__all__ = ["BrailleCanvas"]

# Unicode braille: dot bit for (row within the cell from the top, column within the cell).
_BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.uint8)


class BrailleCanvas:
    """``width`` x ``height`` cells, ``2 width`` x ``4 height`` pixels."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = max(int(width), 1), max(int(height), 1)
        self.bits = np.zeros((self.height, self.width), dtype=np.uint8)
        self.color = np.zeros((self.height, self.width), dtype=np.int16)  # index into self.styles, 0 = none
        self.chars: dict[tuple[int, int], tuple[str, int]] = {}
        self.styles: list[str] = [""]
        self.shading = np.zeros(self.width, dtype=np.int16)  # per cell column: index of a background style

    @property
    def px_width(self) -> int:
        return 2 * self.width

    @property
    def px_height(self) -> int:
        return 4 * self.height

    def _style(self, style: str) -> int:
        if style not in self.styles:
            self.styles.append(style)
        return self.styles.index(style)

    def points(self, x: np.ndarray, y: np.ndarray, style: str) -> None:
        """Set the dots at integer pixel coordinates ``x``, ``y`` (outside the canvas: ignored)."""
        x = np.asarray(x, dtype=np.int64).ravel()
        y = np.asarray(y, dtype=np.int64).ravel()
        keep = (x >= 0) & (x < self.px_width) & (y >= 0) & (y < self.px_height)
        x, y = x[keep], y[keep]
        if x.size == 0:
            return
        top = self.px_height - 1 - y  # row from the top
        cy, cx = top // 4, x // 2
        np.bitwise_or.at(self.bits, (cy, cx), _BITS[top % 4, x % 2])
        self.color[cy, cx] = self._style(style)

    def polyline(self, x: np.ndarray, y: np.ndarray, style: str, every: int = 1) -> None:
        """Straight segments through float pixel coordinates; a NaN breaks the line. ``every`` > 1
        sets only every ``every``-th sample pixel (a dotted line)."""
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        if x.size == 1:
            if np.isfinite(x[0]) and np.isfinite(y[0]):
                self.points(np.round(x), np.round(y), style)
            return
        x0, y0, x1, y1 = x[:-1], y[:-1], x[1:], y[1:]
        ok = np.isfinite(x0) & np.isfinite(y0) & np.isfinite(x1) & np.isfinite(y1)
        x0, y0, x1, y1 = x0[ok], y0[ok], x1[ok], y1[ok]
        if x0.size == 0:
            return
        dx, dy = x1 - x0, y1 - y0
        # samples per segment: one per pixel along its longer side (capped: a wild point off the canvas
        # must not cost millions of samples), all segments sampled at once
        n = np.minimum(np.ceil(np.maximum(np.abs(dx), np.abs(dy))), 2 * (self.px_width + self.px_height))
        n = n.astype(np.int64) + 1
        seg = np.repeat(np.arange(n.size), n)
        step = np.arange(seg.size) - np.repeat(np.cumsum(n) - n, n)
        t = step / np.maximum(n - 1, 1)[seg]
        keep = slice(None, None, max(int(every), 1))
        self.points(np.round(x0[seg] + t * dx[seg])[keep], np.round(y0[seg] + t * dy[seg])[keep], style)

    def polyline_over(self, x: np.ndarray, y: np.ndarray, style: str, under: str) -> None:
        """:meth:`polyline` over cells already drawn in ``under``, which keep their colour in every other
        cell column: where the two lines run together both stay visible (a cell has one colour)."""
        had = np.where(self.bits > 0, self.color, 0) == self._style(under)
        self.polyline(x, y, style)
        keep = had & (self.color == self._style(style)) & (np.arange(self.width) % 2 == 1)[None, :]
        self.color[keep] = self._style(under)

    def shade(self, first: int, last: int, background: str) -> None:
        """Shade the cell columns ``first`` .. ``last`` (inclusive, clipped to the canvas) with the
        colour ``background`` (a colour name: drawn as ``on <colour>``)."""
        lo, hi = max(int(first), 0), min(int(last), self.width - 1)
        if lo <= hi:
            self.shading[lo:hi + 1] = self._style(f"on {background}")

    def hline(self, y: float, style: str, dash: int = 2) -> None:
        """A dashed horizontal line at pixel row ``y``."""
        x = np.arange(self.px_width)
        x = x[(x // dash) % 2 == 0]
        self.points(x, np.full_like(x, round(y)), style)

    def char(self, x: float, y: float, ch: str, style: str) -> None:
        """Put a character (a marker glyph) over the cell holding pixel (``x``, ``y``)."""
        if not (np.isfinite(x) and np.isfinite(y)):
            return
        cx, cy = int(round(x)) // 2, (self.px_height - 1 - int(round(y))) // 4
        if 0 <= cx < self.width and 0 <= cy < self.height:
            self.chars[(cy, cx)] = (ch, self._style(style))

    def rows(self) -> list[Text]:
        """One Rich ``Text`` per cell row, runs of equal colour as spans (built with NumPy, not per cell)."""
        chars = np.where(self.bits > 0, 0x2800 + self.bits.astype(np.int32), 0x20)
        color = np.where(self.bits > 0, self.color, 0).astype(np.int32)
        for (r, c), (ch, st) in self.chars.items():
            chars[r, c], color[r, c] = ord(ch), st
        n = len(self.styles)
        key = color * n + self.shading[None, :]  # (foreground, background) as one number per cell
        out = []
        for r in range(self.height):
            line = "".join(map(chr, chars[r].tolist()))
            row = key[r]
            cuts = (np.flatnonzero(row[1:] != row[:-1]) + 1).tolist()
            starts, ends, ids = [0, *cuts], [*cuts, self.width], row[[0, *cuts]].tolist()
            spans = [Span(a, b, self._key_style(i, n)) for a, b, i in zip(starts, ends, ids, strict=True) if i]
            out.append(Text(line, no_wrap=True, overflow="crop", spans=spans))
        return out

    def _key_style(self, key: int, n: int) -> str:
        fg, bg = self.styles[key // n], self.styles[key % n]
        return f"{fg} {bg}" if fg and bg else fg or bg
