"""Benchmark: the robustness battery (``conf/battery/robustness.yaml``), one sweep per model-error case
and object, through the real ``dloctl sweep``, against the issue's goals.

    python benchmarks/bench_robustness.py [--objects steel_cable,rubber_band] [--cases heterogeneous,grasp]
                                          [--workdir DIR] [--summarize-only] [overrides ...]

Runs ``dloctl sweep battery=robustness object=<o> case=<c> -q --no-report [overrides]`` for every object
and case (a sweep already complete in --workdir is resumed, i.e. not run again), then tabulates per case
and object: trials below 1 mm, failed (> 3 mm), the mean cosine of predicted vs measured marker motion,
the median time to 1 mm, and the divergence-guard and slip stops. The reference is the ``baseline`` case
(the uniform x2 stiffness error alone) measured in the same run. Goals (checked and printed): every
single-error case >= 34/35 below 1 mm and none failed; ``combined`` >= 32/35; mean cosine >= 0.95.
Writes benchmarks/results/robustness.json (the (case, object) entries not measured this time are kept
when they were measured with the same overrides) and prints the table as Markdown (the README's).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "robustness.json"
GOAL_SINGLE, GOAL_COMBINED, GOAL_COSINE = 34, 32, 0.95


def run_case(workdir: Path, obj: str, case: str, overrides: list[str]) -> float:
    exe = shutil.which("dloctl", path=str(Path(sys.executable).parent)) or "dloctl"
    t0 = time.perf_counter()
    proc = subprocess.run([exe, "sweep", "battery=robustness", f"object={obj}", f"case={case}", "-q", "--no-report", *overrides],
                          cwd=workdir, capture_output=True, text=True, check=False)
    if proc.returncode not in (0, 3):
        raise SystemExit(f"dloctl sweep failed ({proc.returncode}): {proc.stderr.strip()}")
    return time.perf_counter() - t0


def sweep_dir(workdir: Path, obj: str, case: str) -> Path | None:
    found = sorted((workdir / "runs" / "sweeps").glob(f"robustness-{case}_{obj}*"))
    return found[-1] if found else None


def figures(d: Path) -> dict[str, Any]:
    from dloctl.loop.runfiles import read_summary

    rows = []
    for f in sorted(d.glob("trial_s*/summary.json")):
        s, problems, _ = read_summary(f)  # checked and typed: a corrupt one is named and left out
        if s is None:
            print(f"skipped {f}: {'; '.join(problems)}")
            continue
        rows.append(s)
    err = [s.final_mean_error_mm for s in rows if not math.isnan(s.final_mean_error_mm)]
    cos = [s.mean_cosine for s in rows if math.isfinite(s.mean_cosine)]
    t1 = [s.time_to_1mm_s for s in rows if s.time_to_1mm_s is not None]
    reasons = [s.reason for s in rows]
    return {
        "trials": len(rows), "below_1mm": sum(e < 1.0 for e in err), "failed": sum(e > 3.0 for e in err),
        "cosine_mean": statistics.fmean(cos) if cos else math.nan, "cosine_std": statistics.pstdev(cos) if len(cos) > 1 else math.nan,
        "median_time_to_1mm_s": statistics.median(t1) if t1 else math.nan,
        "worst_final_mm": max(err) if err else math.nan,
        "divergence_stops": sum("divergence guard" in r for r in reasons), "slip_stops": sum("slip" in r for r in reasons),
        "snaps": sum(s.snaps or 0 for s in rows),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="steel_cable,rubber_band,sheathed_cable")
    ap.add_argument("--cases", default="")
    ap.add_argument("--workdir", default=str(ROOT / "runs" / "bench_robustness"))
    ap.add_argument("--summarize-only", action="store_true")
    args, overrides = ap.parse_known_args()
    from dloctl.sweep.battery import load_battery

    battery = load_battery("robustness")
    cases = [c for c in args.cases.split(",") if c] or list(battery.cases)
    objects = [o for o in args.objects.split(",") if o]
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    table: dict[str, dict[str, Any]] = {}
    for obj in objects:
        for case in cases:
            wall = math.nan if args.summarize_only else run_case(workdir, obj, case, overrides)
            d = sweep_dir(workdir, obj, case)
            if d is None:  # --summarize-only over a case that was not run
                print(f"{case:15s} {obj:15s} not run")
                continue
            fig = figures(d)
            fig["wall_s"] = wall
            table[f"{case}/{obj}"] = fig
            print(f"{case:15s} {obj:15s} {fig['below_1mm']:2d}/{fig['trials']} below 1 mm, {fig['failed']} failed, cosine "
                  f"{fig['cosine_mean']:.3f}, median t(1 mm) {fig['median_time_to_1mm_s']:.1f} s, wall {wall:.0f} s", flush=True)
    goals = {}
    for key, fig in table.items():
        case = key.split("/")[0]
        need = GOAL_COMBINED if case == "combined" else GOAL_SINGLE
        goals[key] = {"below_1mm": fig["below_1mm"] >= need * fig["trials"] / 35, "none_failed": case == "combined" or fig["failed"] == 0,
                      "cosine": fig["cosine_mean"] >= GOAL_COSINE}
    print("\n| case | " + " | ".join(objects) + " |")
    print("|---|" + "---|" * len(objects))
    for case in cases:
        cells = []
        for obj in objects:
            f = table.get(f"{case}/{obj}")
            if f is None:
                cells.append("not run")
                continue
            cells.append(f"{f['below_1mm']}/{f['trials']}, {f['failed']} failed, cos {f['cosine_mean']:.2f}, "
                         f"t1 {f['median_time_to_1mm_s']:.1f} s")
        print(f"| {case} | " + " | ".join(cells) + " |")
    missed = [k for k, g in goals.items() if not all(g.values())]
    print(f"\ngoals (>= {GOAL_SINGLE}/35 and none failed per error, combined >= {GOAL_COMBINED}/35, cosine >= {GOAL_COSINE}): "
          + ("all met" if not missed else f"missed for {', '.join(missed)}"))
    RESULTS.parent.mkdir(exist_ok=True)
    # the (case, object) entries not measured now are kept when they were measured with the same overrides
    try:
        old = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    except (OSError, ValueError) as err:
        print(f"{RESULTS}: earlier results not kept ({err})")
        old = {}
    if isinstance(old, dict) and old.get("overrides") == overrides:
        table = {**{k: v for k, v in old.get("cases", {}).items() if k not in table}, **table}
        goals = {**{k: v for k, v in old.get("goals", {}).items() if k not in goals}, **goals}
    RESULTS.write_text(json.dumps({"overrides": overrides, "cases": table, "goals": goals}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
