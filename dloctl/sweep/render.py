"""A tiny document model rendered twice: Markdown (images linked) and self-contained HTML (images
embedded as base64), so report.md and report.html always say the same thing."""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

__all__ = ["Doc", "md_table", "fmt"]


def fmt(v: Any) -> str:
    """Numbers to 4 significant digits, NaN/None as an em dash; everything else as text."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3e}"
    try:
        if pd.isna(v):
            return "—"
    except (TypeError, ValueError):
        pass
    return str(v)


def md_table(df: pd.DataFrame, index: bool = False) -> str:
    cols = ([df.index.name or ""] if index else []) + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for idx, row in df.iterrows():
        cells = ([fmt(idx)] if index else []) + [fmt(v).replace("|", "\\|") for v in row.tolist()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


@dataclass
class Doc:
    title: str
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, text: str) -> None:
        self.blocks.append(("h", text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, df: pd.DataFrame, index: bool = False) -> None:
        self.blocks.append(("table", (df, index)))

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
            "padding:2px 6px;text-align:right}th{background:#f3f3f3}img{max-width:100%}"
            "figcaption{font-style:italic;font-size:12px}</style></head><body>",
            f"<h1>{html.escape(self.title)}</h1>",
        ]
        for kind, data in self.blocks:
            if kind == "h":
                out.append(f"<h2>{html.escape(data)}</h2>")
            elif kind == "p":
                out.append(f"<p>{html.escape(data)}</p>")
            elif kind == "table":
                df, index = data
                shown = df.map(fmt) if hasattr(df, "map") else df.applymap(fmt)
                out.append(shown.to_html(index=index, border=0, escape=True))
            elif kind == "img":
                path, caption = data
                b64 = base64.b64encode(path.read_bytes()).decode("ascii")
                out.append(f"<figure><img src='data:image/png;base64,{b64}' alt='{html.escape(caption)}'>"
                           f"<figcaption>{html.escape(caption)}</figcaption></figure>")
        out.append("</body></html>")
        return "\n".join(out)
