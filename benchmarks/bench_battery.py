"""Benchmark: the paper's 35-trial bi-arm battery per object, through the real ``dloctl sweep``.

For each object the battery runs twice from scratch: with one worker per core, then with 1 worker (the
reference); the figure is the wall time of the whole command (process start, numba cache load, trials;
the report is built apart), and the ratio is the speed-up. The two runs must agree bit for bit on every
trial's final error (the sweep is reproducible whatever the parallelism). The convergence figures are
compared with the goal (>= 34/35 below 1 mm, mean cosine >= 0.98) and the paper (6/35 above 1 mm,
4 failed; Table II).

    python benchmarks/bench_battery.py [--objects rubber_band,steel_cable] [--trials 35] [--workdir DIR]
    python benchmarks/bench_battery.py --summarize-only --workdir DIR   # figures again, times kept

Prints the figures and writes benchmarks/results/battery.json. The run directories go to a temporary
directory unless --workdir is given (35 traces per sweep are tens to hundreds of MB).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pandas as pd

from dloctl.sweep.metrics import PAPER_COSINE, paper_summary
from dloctl.sweep.paper import EXPERIMENTS
from dloctl.sweep.render import md_table
from dloctl.sweep.report import build_report, compare

OBJECTS = ("rubber_band", "steel_cable", "sheathed_cable")
GOAL_BELOW_1MM = 34  # of 35
GOAL_COSINE = 0.98
PER_TRIAL = ["seed", "outcome", "status", "initial_error_mm", "final_mean_error_mm", "time_to_1mm_s",
             "exp_rate_per_s", "mean_cosine", "wall_s"]
RESULTS = Path(__file__).resolve().parent / "results" / "battery.json"
_EXP1 = EXPERIMENTS[1]  # the paper's experiment 1 (V-A), the counts its results file records
PAPER_EXP1 = {"trials": _EXP1.trials, "above_1mm": _EXP1.above_1mm, "failed": _EXP1.failed}


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def sweep(obj: str, trials: int, jobs: int, out: Path, report: bool) -> float:
    """Wall time [s] of one ``dloctl sweep`` of the biarm35 battery from an empty directory."""
    if out.exists():
        shutil.rmtree(out)
    exe = shutil.which("dloctl", path=str(Path(sys.executable).parent)) or "dloctl"
    cmd = [exe, "sweep", "battery=biarm35", f"object={obj}", f"seeds=0-{trials - 1}", "-j", str(jobs),
           "--out", str(out), "-q"] + ([] if report else ["--no-report"])
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return wall


def finals(out: Path) -> dict[str, Any]:
    """Each trial's final mean error [mm] (None for NaN, so two sweeps compare with ==), read through
    the checked reader (:func:`dloctl.loop.runfiles.read_summary`)."""
    from dloctl.loop.runfiles import read_summary

    res = {}
    for d in sorted(out.glob("trial_s*")):
        s, problems, _ = read_summary(d / "summary.json")
        if s is None:
            raise SystemExit(f"{d}: no valid summary.json ({'; '.join(problems) or 'missing'})")
        res[d.name] = nan_none(s.final_mean_error_mm)
    return res


def code_state() -> str:
    """The commit and a hash of the uncommitted changes to tracked files: the benchmark measures the
    working tree, which others may edit while it runs."""
    repo = Path(__file__).resolve().parents[1]

    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=repo, capture_output=True, text=True).stdout

    # the benchmark's own results file is rewritten after every object: not a change of the code
    diff = hashlib.sha1(git("diff", "HEAD", "--", ".", ":(exclude)benchmarks/results").encode()).hexdigest()[:8]
    return git("rev-parse", "--short", "HEAD").strip() + "+" + diff


def nan_none(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def convergence(obj: str, par: Path, trials: int) -> dict[str, Any]:
    """The convergence figures of the sweep in ``par``, from its run directories (report rebuilt)."""
    build_report(par)
    df = pd.read_parquet(par / "report" / "trials.parquet")
    s = paper_summary(df)
    ref = PAPER_COSINE.get(obj, (math.nan, math.nan))
    print(f"  below 1 mm {s['converged']}/{s['trials']} (goal >= {GOAL_BELOW_1MM}/35), above 1 mm "
          f"{s['above_1mm']} (paper 6/35), failed > 3 mm {s['failed']} (paper 4/35), errors {s['error']}")
    print(f"  cosine {s['cosine_mean']:.4f} ± {s['cosine_std']:.4f} (goal >= {GOAL_COSINE}; paper "
          f"{ref[0]:.4f} ± {ref[1]:.4f}); median final error {s['final_error_median_mm']:.3f} mm; "
          f"median time to 1 mm {s['time_to_1mm_median_s']:.2f} s; sum of trial wall times "
          f"{df['wall_s'].sum():.1f} s, slowest trial {df['wall_s'].max():.1f} s", flush=True)
    return {
        "summary": {k: (nan_none(v) if isinstance(v, float) else v) for k, v in s.items()},
        "goal_met": bool(s["converged"] >= GOAL_BELOW_1MM * trials / 35 and s["cosine_mean"] >= GOAL_COSINE),
        "trial_wall_s_sum": nan_none(float(df["wall_s"].sum())),
        "trial_wall_s_max": nan_none(float(df["wall_s"].max())),
        "per_trial": json.loads(df[PER_TRIAL].to_json(orient="records", double_precision=15)),  # NaN -> null
        "report": str(par / "report" / "report.html"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--trials", type=int, default=35)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--skip-serial", action="store_true", help="no 1-worker reference run (no speed-up figure)")
    ap.add_argument("--summarize-only", action="store_true",
                    help="recompute the convergence figures from the run directories in --workdir; keep the times")
    args = ap.parse_args()
    objects = [o for o in args.objects.split(",") if o]
    n = cores()
    results: dict[str, Any]
    if args.summarize_only:
        if args.workdir is None:
            raise SystemExit("--summarize-only needs the --workdir of the run")
        results = json.loads(RESULTS.read_text(encoding="utf-8"))
        for obj in objects:
            print(f"{obj}:")
            results["objects"].setdefault(obj, {}).update(convergence(obj, args.workdir / f"{obj}_j{n}", args.trials))
        table, cos, _ = compare([args.workdir / f"{obj}_j{n}" for obj in objects])
        results["comparison"] = json.loads(table.to_json(orient="records", double_precision=15))
        results["summarized"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        RESULTS.write_text(json.dumps(results, indent=1), encoding="utf-8")
        print(md_table(table), "", md_table(cos, index=True), f"wrote {RESULTS}", sep="\n")
        return 0
    work = args.workdir or Path(tempfile.mkdtemp(prefix="dloctl_bench_battery_"))
    results = {
        "benchmark": "biarm35 battery per object through dloctl sweep (joblib launcher)",
        "trials": args.trials, "cores": n, "python": platform.python_version(), "machine": platform.machine(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"), "workdir": str(work),
        "goal": {"below_1mm": f">= {GOAL_BELOW_1MM}/35", "cosine_mean": f">= {GOAL_COSINE}"},
        "paper": {"exp1": PAPER_EXP1, "table2_cosine": PAPER_COSINE}, "objects": {},
    }

    def save() -> None:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(results, indent=1), encoding="utf-8")

    # all cores first: the convergence figures come early (results are saved after every sweep)
    parallel_dirs = []
    for obj in objects:
        par = work / f"{obj}_j{n}"
        print(f"{obj}: {args.trials} trials with {n} workers ...", flush=True)
        state0 = code_state()
        parallel_s = sweep(obj, args.trials, n, par, report=False)
        parallel_dirs.append(par)
        print(f"  wall {parallel_s:.1f} s ({n} workers)")
        results["objects"][obj] = {
            f"wall_s_{n}_workers": nan_none(parallel_s), "wall_s_1_worker": None, "speedup": None,
            "bit_identical_across_workers": None, **convergence(obj, par, args.trials),
            "code_state": [state0, code_state()],
        }
        save()
    table, cos, _ = compare(parallel_dirs)
    print()
    print(md_table(table))
    print()
    print(md_table(cos, index=True), flush=True)
    results["comparison"] = json.loads(table.to_json(orient="records", double_precision=15))

    # then the 1-worker reference of the same battery, and the ratio
    for obj in [] if args.skip_serial else objects:
        r = results["objects"][obj]
        print(f"{obj}: {args.trials} trials with 1 worker (the reference) ...", flush=True)
        serial_s = sweep(obj, args.trials, 1, work / f"{obj}_j1", report=False)
        parallel_s = r[f"wall_s_{n}_workers"]
        same = finals(work / f"{obj}_j1") == finals(work / f"{obj}_j{n}")
        r.update({"wall_s_1_worker": serial_s, "speedup": serial_s / parallel_s, "bit_identical_across_workers": same})
        r["code_state"].append(code_state())
        print(f"  wall: 1 worker {serial_s:.1f} s (reference), {n} workers {parallel_s:.1f} s, "
              f"speed-up x{serial_s / parallel_s:.2f}; every final error bit-identical across worker counts: {same}")
        if len(set(r["code_state"])) > 1:
            print(f"  WARNING: the working tree changed between these runs ({' -> '.join(r['code_state'])}); "
                  "they did not run the same code")
        save()
    save()
    print(f"\nwrote {RESULTS}; run directories in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
