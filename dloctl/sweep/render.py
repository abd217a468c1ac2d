"""A tiny document model rendered twice: Markdown (images linked) and self-contained HTML (images
embedded as base64), so report.md and report.html always say the same thing."""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["Doc", "md_table", "fmt", "column_format", "formatted"]


def fmt(v: Any, spec: str | None = None) -> str:
    """``v`` with format ``spec`` (``"d"``: an integer); NaN, NA and None as an em dash; text as is.
    Without ``spec``: integers as integers, floats to 4 significant digits."""
    if v is None or v is pd.NA:
        return "—"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return f"{int(v):d}" if spec in (None, "d") else format(float(v), spec)
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if not math.isfinite(x):
            return "—"
        if spec == "d":
            return f"{round(x):d}" if x.is_integer() else f"{x:.4g}"
        return format(x, spec) if spec else (f"{x:.4g}" if abs(x) < 1e5 else f"{x:.3e}")
    try:
        if pd.isna(v):
            return "—"
    except (TypeError, ValueError):
        pass
    return str(v)


# column-name rules, first match wins: one format per column, whatever its values
_NAME_RULES = (
    (("cosine",), ".4f"), (("_r2",), ".4f"), (("stiffness_scale",), ".3f"), (("_mm",), ".3f"), (("_ms",), ".3f"),
    (("_hz", "_hz_median"), ".0f"), (("_per_s",), ".3f"), (("_s",), ".2f"),
)


def column_format(name: Any, values: pd.Series) -> str | None:
    """The one format of a table column: integers as integers (an integer dtype, or a float column that
    holds counts only), then by the name's unit suffix (``_mm`` 3 decimals, ``_s`` 2, ``_hz`` 0,
    cosines 4, ...), else fixed decimals giving the column's largest value 4 significant digits
    (scientific for the whole column from 1e6 up). None for text."""
    if pd.api.types.is_bool_dtype(values) or not pd.api.types.is_numeric_dtype(values):
        return None
    if pd.api.types.is_integer_dtype(values):
        return "d"
    text = str(name)
    for suffixes, spec in _NAME_RULES:
        if any(text.endswith(x) or (x == "cosine" and x in text) for x in suffixes):
            return spec
    v = values.to_numpy(dtype=float, na_value=np.nan)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    top = float(np.abs(v).max())
    if top >= 1e6:
        return ".3e"
    if top == 0:
        return ".0f"
    return f".{int(min(max(3 - math.floor(math.log10(top)), 0), 6))}f"


def formatted(df: pd.DataFrame, index: bool = False, formats: dict[Any, str] | None = None,
              row_formats: dict[Any, str] | None = None) -> tuple[list[str], list[list[str]]]:
    """(header, rows of cells) of ``df`` as text: ``row_formats`` (by index label) win, then ``formats``
    (by column), then :func:`column_format`."""
    formats = formats or {}
    col_specs = {c: formats.get(c, column_format(c, df[c])) for c in df.columns}
    header = ([str(df.index.name or "")] if index else []) + [str(c) for c in df.columns]
    rows = []
    for idx, row in df.iterrows():
        spec_row = (row_formats or {}).get(idx)
        cells = [fmt(idx)] if index else []
        cells += [fmt(v, spec_row or col_specs[c]) for c, v in row.items()]
        rows.append(cells)
    return header, rows


def md_table(df: pd.DataFrame, index: bool = False, formats: dict[Any, str] | None = None,
             row_formats: dict[Any, str] | None = None) -> str:
    header, rows = formatted(df, index, formats, row_formats)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |" for cells in rows]
    return "\n".join(lines)


@dataclass
class Doc:
    title: str
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, text: str) -> None:
        self.blocks.append(("h", text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, df: pd.DataFrame, index: bool = False, formats: dict[Any, str] | None = None,
              row_formats: dict[Any, str] | None = None) -> None:
        """A table; numbers formatted per column (:func:`formatted`)."""
        self.blocks.append(("table", (df, index, formats, row_formats)))

    def code(self, text: str) -> None:
        """A command or other literal text, shown as is."""
        self.blocks.append(("code", text))

    def image(self, path: Path | None, caption: str) -> None:
        if path is not None:
            self.blocks.append(("img", (Path(path), caption)))

    def markdown(self, base: Path) -> str:
        out = [f"# {self.title}", ""]
        for kind, data in self.blocks:
            if kind == "h":
                out += [f"## {data}", ""]
            elif kind == "p":
                out += [data, ""]
            elif kind == "table":
                out += [md_table(*data), ""]
            elif kind == "code":
                out += ["```", data, "```", ""]
            elif kind == "img":
                path, caption = data
                out += [f"![{caption}]({path.relative_to(base).as_posix()})", "", f"*{caption}*", ""]
        return "\n".join(out)

    def html(self) -> str:
        out = [
            "<!DOCTYPE html><html><head><meta charset='utf-8'>",
            f"<title>{html.escape(self.title)}</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
            "table{border-collapse:collapse;font-size:12px;margin:0.5em 0}td,th{border:1px solid #ccc;"
            "padding:2px 6px;text-align:right;white-space:nowrap}th{background:#f3f3f3}img{max-width:100%}"
            ".wide{overflow-x:auto;max-width:100%}code{font-size:12px}"
            "figcaption{font-style:italic;font-size:12px}</style></head><body>",
            f"<h1>{html.escape(self.title)}</h1>",
        ]
        for kind, data in self.blocks:
            if kind == "h":
                out.append(f"<h2>{html.escape(data)}</h2>")
            elif kind == "p":
                out.append(f"<p>{html.escape(data)}</p>")
            elif kind == "code":
                out.append(f"<div class='wide'><pre><code>{html.escape(data)}</code></pre></div>")
            elif kind == "table":
                header, rows = formatted(*data)
                head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
                body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>" for cells in rows)
                # a wide table scrolls inside its own box instead of running off the page
                out.append(f"<div class='wide'><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>")
            elif kind == "img":
                path, caption = data
                b64 = base64.b64encode(path.read_bytes()).decode("ascii")
                out.append(f"<figure><img src='data:image/png;base64,{b64}' alt='{html.escape(caption)}'>"
                           f"<figcaption>{html.escape(caption)}</figcaption></figure>")
        out.append("</body></html>")
        return "\n".join(out)
