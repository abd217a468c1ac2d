"""The first real-time cycle: cycle 0's compute time with the t = 0 search in cycle 0 (``task.t0_search=in_loop``)
and before the loop (``auto``), on the simulated rod paced at ``controller.dt_s`` (``clock=realtime``).

Each run is a fresh ``dloctl run clock=realtime task.max_iterations=N ui=none record=none`` process (the
kernels' warm-up runs first, as for any real-time trial: docs/franka.md), the modes alternating run by
run so that both see the same machine load. Read back from the run directory: cycle 0's compute
(trace ``timing_ms.cycle`` of iteration 0) and its estimation part, ``first_cycle_s`` (cycle 0's wall
time on the loop's clock), the t = 0 search's own time where it ran before the loop (cycle 0's event),
the largest frame age of the trial and its status. Printed: per run, then the medians per mode, the
reference (``in_loop``) and the ratio auto / in_loop, and how many cycles 0 fit the issue's bound of two
periods. ``--fresh-cache`` gives every run an empty ``NUMBA_CACHE_DIR`` (a fresh install: ~30 s of
compilation per run before the devices open).

Run: ``python benchmarks/bench_first_cycle.py [--runs 3] [--iterations 5] [--fresh-cache] [--out results/first_cycle.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

MODES = ("in_loop", "auto")


def one_run(mode: str, iterations: int, work: Path, fresh_cache: bool) -> dict[str, Any]:
    """One ``dloctl run`` under ``clock=realtime`` with ``task.t0_search=mode``; its cycle 0 figures."""
    run_dir = work / "run"
    env = dict(os.environ)
    if fresh_cache:
        cache = work / "numba"
        cache.mkdir()
        env["NUMBA_CACHE_DIR"] = str(cache)
    cmd = [sys.executable, "-m", "dloctl.cli", "run", "clock=realtime", f"task.t0_search={mode}", f"task.max_iterations={iterations}",
           "ui=none", "record=none", f"hydra.run.dir={run_dir}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        raise SystemExit(f"dloctl run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    summary = json.loads(summary_path.read_text())
    rows = [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()]
    first = rows[0]
    event = first.get("event", "")
    prefix = "t = 0 search before the loop: "
    search_s = float(event.split(prefix, 1)[1].split(" s", 1)[0]) if prefix in event else float("nan")
    setup = json.loads((run_dir / "setup.json").read_text())
    return {"mode": mode, "cycle0_ms": first["timing_ms"]["cycle"], "estimation0_ms": first["timing_ms"].get("estimation"),
            "first_cycle_s": summary["first_cycle_s"], "search_before_loop_s": search_s,
            "t0_before_loop": setup["t0_before_loop"], "max_frame_age_s": max(r["frame_age_s"] for r in rows),
            "status": summary["status"], "iterations": summary["iterations"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per mode")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--fresh-cache", action="store_true", help="an empty NUMBA_CACHE_DIR for every run")
    ap.add_argument("--out", type=Path, default=None, help="write the runs and medians as JSON here")
    args = ap.parse_args()
    runs: list[dict[str, Any]] = []
    for k in range(args.runs):
        for mode in MODES:
            with tempfile.TemporaryDirectory() as tmp:
                r = one_run(mode, args.iterations, Path(tmp), args.fresh_cache)
            runs.append(r)
            print(f"run {k} {mode:8s}: cycle 0 compute {r['cycle0_ms']:8.2f} ms (estimation {r['estimation0_ms']:8.2f} ms), "
                  f"first_cycle_s {r['first_cycle_s'] * 1e3:8.2f} ms, search before the loop {r['search_before_loop_s'] * 1e3:7.1f} ms, "
                  f"max frame age {r['max_frame_age_s'] * 1e3:6.1f} ms, {r['status']} after {r['iterations']}", flush=True)
    med = {m: statistics.median(r["cycle0_ms"] for r in runs if r["mode"] == m) for m in MODES}
    two_periods_ms = 2e3 * 0.01  # controller.dt_s's default 10 ms
    for m in MODES:
        fit = sum(r["first_cycle_s"] * 1e3 <= two_periods_ms for r in runs if r["mode"] == m)
        print(f"{m:8s}: median cycle 0 compute {med[m]:.2f} ms; cycles 0 within two periods ({two_periods_ms:.0f} ms): {fit}/{args.runs}")
    print(f"auto {med['auto']:.2f} ms vs reference in_loop {med['in_loop']:.2f} ms: ratio {med['auto'] / med['in_loop']:.3f}")
    if args.out is not None:
        args.out.write_text(json.dumps({"runs": runs, "median_cycle0_ms": med, "fresh_cache": args.fresh_cache}, indent=1))


if __name__ == "__main__":
    main()
