"""``dloctl report SWEEP [SWEEP ...] [--out DIR]``.

One sweep: its report in ``SWEEP/report/`` (or ``--out``). Several: one comparison table on stdout,
and with ``--out`` also written there (comparison.md, .html, .csv).
"""

from __future__ import annotations

import sys
from pathlib import Path

from dloctl.errors import ConfigError

__all__ = ["main", "USAGE"]

USAGE = """usage: dloctl report SWEEP_DIR [SWEEP_DIR ...] [--out DIR]

One sweep directory (or one run directory): report.md, report.html, trials.csv, trials.parquet and
figures in SWEEP_DIR/report/ (or DIR). Several: a comparison table, one row per sweep.
A trial whose summary.json or trace.jsonl does not check is marked corrupt (one warning line each).
Exit code: 0 report written, 2 usage error (not a directory, no runs in it).
"""


def main(args: list[str]) -> int:
    if not args or any(a in ("-h", "--help") for a in args):
        print(USAGE)
        return 0 if args else 2
    paths: list[str] = []
    out: Path | None = None
    it = iter(args)
    for item in it:
        if item == "--out":
            value = next(it, None)
            if value is None:
                raise ConfigError("--out needs a directory")
            out = Path(value)
        elif item.startswith("--out="):
            out = Path(item.partition("=")[2])
        elif item.startswith("-"):
            raise ConfigError(f"unknown option {item!r}; see dloctl report --help")
        else:
            paths.append(item)
    for p in paths:
        if not Path(p).is_dir():
            raise ConfigError(f"{p!r} is not a directory (give sweep directories, e.g. runs/sweeps/<sweep>)")
    if not paths:
        raise ConfigError("give at least one sweep directory")
    if len(paths) == 1:
        from dloctl.sweep.report import build_report

        result = build_report(paths[0], out)
        for line in result.warnings:
            print(f"dloctl report: {line}", file=sys.stderr)
        print(result.headline)
        print(f"report: {result.markdown}\n        {result.html}\n        {result.csv}\n        {result.parquet}")
        return 0
    from dloctl.sweep.metrics import COSINE_ROWS
    from dloctl.sweep.render import md_table
    from dloctl.sweep.report import compare

    warnings: list[str] = []
    table, cos, doc = compare(paths, warnings)
    for line in warnings:
        print(f"dloctl report: {line}", file=sys.stderr)
    print(md_table(table))
    if len(cos):
        print()
        print(md_table(cos, index=True, row_formats=COSINE_ROWS))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "comparison.md").write_text(doc.markdown(out), encoding="utf-8")
        (out / "comparison.html").write_text(doc.html(), encoding="utf-8")
        table.to_csv(out / "comparison.csv", index=False)
        print(f"comparison: {out / 'comparison.md'}")
    return 0
