"""``dloctl report SWEEP [SWEEP ...] [--out DIR]``.

One sweep: its report in ``SWEEP/report/`` (or ``--out``). Several: one comparison table on stdout,
and with ``--out`` also written there (comparison.md, .html, .csv).
"""

from __future__ import annotations

import sys
from pathlib import Path

from dloctl.errors import ConfigError

__all__ = ["main", "USAGE", "not_a_sweep_dir"]

USAGE = """usage: dloctl report SWEEP_DIR [SWEEP_DIR ...] [seeds=0-9] [--out DIR]

One sweep directory (or one run directory): report.md, report.html, trials.csv, trials.parquet and
figures in SWEEP_DIR/report/ (or DIR). Several: a comparison table, one row per sweep, and for the
three objects of one bi-arm battery the pooled comparison with the paper's experiment 1.
seeds: only these trials (a sweep directory keeps every seed range run into it; dloctl sweep's own
report is over the seeds it was given). A sweep run with overrides is in
runs/sweeps/<battery>_<object>_<hash of the overrides>: the sweep prints its directory.
A trial whose summary.json or trace.jsonl does not check is marked corrupt (one warning line each).
Exit code: 0 report written, 2 usage error (not a directory, no runs in it).
"""


def main(args: list[str]) -> int:
    if not args or any(a in ("-h", "--help") for a in args):
        print(USAGE)
        return 0 if args else 2
    paths: list[str] = []
    out: Path | None = None
    seeds: list[int] | None = None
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
        elif item.startswith("seeds="):
            from dloctl.sweep.battery import parse_seeds

            seeds = parse_seeds(item.partition("=")[2])
        else:
            paths.append(item)
    for p in paths:
        if not Path(p).is_dir():
            raise ConfigError(not_a_sweep_dir(Path(p)))
    if not paths:
        raise ConfigError("give at least one sweep directory")
    if len(paths) == 1:
        from dloctl.sweep.report import build_report

        result = build_report(paths[0], out, seeds)
        for line in result.warnings:
            print(f"dloctl report: {line}", file=sys.stderr)
        print(result.headline)
        print(f"report: {result.markdown}\n        {result.html}\n        {result.csv}\n        {result.parquet}")
        return 0
    from dloctl.sweep.metrics import COSINE_ROWS
    from dloctl.sweep.render import md_table
    from dloctl.sweep.report import compare

    warnings: list[str] = []
    table, cos, doc = compare(paths, warnings, seeds, out)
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


def not_a_sweep_dir(path: Path) -> str:
    """The line for a report path that is not a directory; it names the sweeps of the same battery and
    object run with overrides (``<path>_<hash>``, their overrides from sweep.json) when there are any."""
    import json

    parent = path.parent if str(path.parent) else Path(".")
    found = []
    if parent.is_dir() and path.name:
        for d in sorted(parent.glob(f"{path.name}_*")):
            try:
                meta = json.loads((d / "sweep.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            extra = meta.get("user_overrides") if isinstance(meta, dict) else None
            found.append(f"{d} ({' '.join(map(str, extra)) if isinstance(extra, list) and extra else 'with overrides'})")
    if found:
        return (f"{str(path)!r} is not a directory; a sweep run with overrides gets a hash of them in its name: "
                f"{', '.join(found[:3])}{', ...' if len(found) > 3 else ''}")
    return f"{str(path)!r} is not a directory (give sweep directories, e.g. runs/sweeps/<sweep>)"
