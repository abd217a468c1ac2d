"""A/B timing against an earlier commit on the same machine: ``python benchmarks/bench_ab.py --ref COMMIT``.

On a shared host the same benchmark's medians move by tens of percent from one run to the next (the
neighbours' load), more than most changes it is meant to measure. This script runs ``bench_loop.py
--quick`` (or ``--bench`` ARGS) alternately on the commit ``--ref`` and on the working tree, ``--runs``
times each, so both see the same spread of load, and prints per row the range and median of each side
in IVPs of its own run (the figure that moves least with the load) and in µs.

The reference runs from a temporary ``git worktree`` of ``--ref`` put first on ``PYTHONPATH`` (its
``dloctl``, and its ``plugins/`` and ``conf/`` under the names they are installed as, ``dloctl_plugins``
and ``dloctl_conf``), in the same venv as the working tree: the reference's own third-party pins are not
reinstalled, so a ``--ref`` older than a dependency change measures with today's dependencies. Its numba
kernels compile once into the usual cache (their files differ from the working tree's). Results:
``--out`` (JSON, every run's rows).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BENCH = "bench_loop.py --quick --objects steel_cable"


def _worktree(ref: str, where: Path) -> Path:
    """A detached worktree of ``ref`` at ``where`` / src, with a folder ``where`` / names mapping the
    installed package names to its folders; returns the PYTHONPATH prefix's first entry (the tree)."""
    tree = where / "src"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), ref], check=True)
    names = where / "names"
    names.mkdir()
    (names / "dloctl_plugins").symlink_to(tree / "plugins")
    (names / "dloctl_conf").symlink_to(tree / "conf")
    return tree


def _run(tree: Path, pythonpath: str | None, bench: list[str], out: Path) -> list[dict[str, Any]]:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, str(tree / "benchmarks" / bench[0]), *bench[1:], "--out", str(out)]
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if not out.exists():
        raise SystemExit(f"bench_ab: {' '.join(cmd)} wrote no results (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    data = json.loads(out.read_text())
    return list(data["rows"] if isinstance(data, dict) and "rows" in data else data)


def _key(row: dict[str, Any]) -> str:
    return f"{row.get('group', '')} | {row.get('object', '')} | {row.get('case', '')}"


def summarize(runs: dict[str, list[list[dict[str, Any]]]]) -> list[tuple[str, dict[str, tuple[float, float, float, float, float, float]]]]:
    """Per row key: per side (min, median, max) of its IVPs and of its µs over the runs."""
    keys: list[str] = []
    for side in runs.values():
        for rows in side:
            for r in rows:
                if _key(r) not in keys:
                    keys.append(_key(r))
    table = []
    for k in keys:
        per: dict[str, tuple[float, float, float, float, float, float]] = {}
        for side, side_runs in runs.items():
            vals = [r for rows in side_runs for r in rows if _key(r) == k and r.get("median_us") is not None]
            ivps = [float(r["ivps"]) for r in vals if r.get("ivps") is not None]
            us = [float(r["median_us"]) for r in vals]
            if us:
                iv = (min(ivps), statistics.median(ivps), max(ivps)) if ivps else (float("nan"),) * 3
                per[side] = (*iv, min(us), statistics.median(us), max(us))
        table.append((k, per))
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", required=True, help="the commit to compare with (any git revision)")
    ap.add_argument("--runs", type=int, default=3, help="runs of each side, alternating (default 3)")
    ap.add_argument("--bench", default=DEFAULT_BENCH,
                    help=f"the benchmark and its arguments, from benchmarks/ (default: {DEFAULT_BENCH!r}); it must take --out")
    ap.add_argument("--rows", default="closed,cycle,stage", help="row groups to print (comma-separated; default closed,cycle,stage)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ab.json")
    args = ap.parse_args(argv)
    bench = shlex.split(args.bench)
    groups = set(args.rows.split(","))
    with tempfile.TemporaryDirectory(prefix="dloctl-ab-") as tmp:
        where = Path(tmp)
        tree = _worktree(args.ref, where)
        ref_path = os.pathsep.join([str(tree), str(where / "names")])
        runs: dict[str, list[list[dict[str, Any]]]] = {"ref": [], "new": []}
        try:
            for i in range(args.runs):
                runs["ref"].append(_run(tree, ref_path, bench, where / f"ref_{i}.json"))
                runs["new"].append(_run(ROOT, None, bench, where / f"new_{i}.json"))
                print(f"run {i + 1} of {args.runs} done", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
    table = summarize(runs)
    print(f"\n{args.ref} (ref) against the working tree (new), {args.runs} alternating runs of {args.bench}: IVPs min / median / max [µs median]")
    for k, per in table:
        if k.split(" | ")[0] not in groups:
            continue
        cells = []
        for side in ("ref", "new"):
            if side in per:
                a, m, b, _, um, _ = per[side]
                cells.append(f"{side} {a:5.1f} / {m:5.1f} / {b:5.1f} [{um:8.1f}]")
            else:
                cells.append(f"{side} {'-':>28}")
        print(f"  {k[:78]:78s}  {cells[0]}   {cells[1]}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"ref": args.ref, "bench": args.bench, "runs": runs}, indent=1))
    print(f"\nwritten {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
