"""Benchmark: the biarm35 battery with ``estimator=force_torque`` at two sensor-noise classes.

For each object and noise class it runs the battery's trials (``task=biarm``, one seed each, the
battery's defaults otherwise) with the simulated wrench sensor of ``sim_rod`` switched on:

- ``ft``: an F/T sensor (``wrench_sensor=ft_sensor``, σ 0.05 N, 0.002 N m per axis, 1 kHz);
- ``franka``: Franka's joint-torque estimate (``wrench_sensor=franka_estimate``, σ 0.5 N, 0.05 N m, 1 kHz);
- ``none``: no sensor errors (``wrench_sensor=ideal``).

It prints, per object and class: trials below 1 mm, above 1 mm (failed, > 3 mm), median time to 1 mm,
median final error, the stiffness factor found, and the battery's wall time on ``--jobs`` workers, beside
the ``fit`` estimator's figures from ``benchmarks/results/battery.json`` (the reference, measured on this
machine by ``bench_battery.py``) and the goal (>= 34/35 below 1 mm at F/T-sensor noise).

    python benchmarks/bench_force_torque.py [--objects rubber_band,steel_cable] [--noise ft,franka]
        [--seeds 0-34] [--jobs 2] [--tag NAME] [--results FILE] [key=value ...]
    python benchmarks/bench_force_torque.py --static --seeds 0-2   # the direct estimate's accuracy on a still scene

Trials run in-process in ``--jobs`` forked workers through ``dloctl.loop.runner.build_trial`` (what
``dloctl run`` does; the runner hands ``Robot.wrenches()``, read with the gripper poses, to the estimator
as ``EstimatorInput.wrenches``). Results go to
benchmarks/results/force_torque.json.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "force_torque.json"
BATTERY = Path(__file__).resolve().parent / "results" / "battery.json"
NOISE = {
    "none": ["robot.params.wrench_sensor=ideal"],
    "ft": ["robot.params.wrench_sensor=ft_sensor", "robot.params.wrench_noise_force_n=0.05",
           "robot.params.wrench_noise_moment_nm=0.002", "robot.params.wrench_rate_hz=1000"],
    "franka": ["robot.params.wrench_sensor=franka_estimate", "robot.params.wrench_noise_force_n=0.5",
               "robot.params.wrench_noise_moment_nm=0.05", "robot.params.wrench_rate_hz=1000"],
}


def run_one(args: tuple[int, list[str]]) -> dict[str, Any]:
    seed, overrides = args
    from dloctl.cli import rewrite_overrides
    from dloctl.config import compose_config
    from dloctl.loop.runner import build_trial

    cfg = compose_config(rewrite_overrides(["ui=none", "task=biarm", f"seed={seed}", *overrides]))[1]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        cfg.run_dir = tmp
        trial = build_trial(cfg, [])
        s = trial.run()
        est = trial.plugins.estimator
    return {"seed": seed, "status": s.status, "final_mm": s.final_mean_error_mm, "time_to_1mm_s": s.time_to_1mm_s,
            "stiffness": s.stiffness_scale, "snaps": s.snaps, "wall_s": time.perf_counter() - t0,
            "missing_wrenches": getattr(est, "missing_wrenches", None)}


def static_scene(objects: list[str], seeds: list[int]) -> None:
    """The paper's direct estimate on a still scene, the model given the object's exact stiffness: how
    far the model integrated from Γ̂0 (after 1 s of samples through the filter) lands from the markers."""
    import numpy as np
    from dloctl_plugins.estimators.force_torque import ForceTorqueConfig, ForceTorqueEstimator, FTMode

    from dloctl.cli import rewrite_overrides
    from dloctl.config import compose_config
    from dloctl.contracts import EstimatorInput, Frame
    from dloctl.loop.runner import build_trial
    from dloctl.rod.ivp import plan_points, positions_at

    for obj in objects:
        for noise in ("ft", "franka"):
            errs = []
            for seed in seeds:
                cfg = compose_config(rewrite_overrides(["ui=none", "task=biarm", f"seed={seed}", f"object={obj}", *NOISE[noise]]))[1]
                trial = build_trial(cfg, [])
                trial._build_plugins()  # the task set up, the object placed; no loop
                robot, ctx = trial.plugins.robot, trial.context
                est = ForceTorqueEstimator(ForceTorqueConfig(mode=FTMode.direct, adapt_stiffness=False), ctx)
                est.model = est.base_model = robot.world.model  # the exact stiffness: only the sensor's errors are left
                g = None
                for k in range(100):
                    robot.command(np.zeros((2, 6)), 0.01)
                    m = robot.world.markers()
                    data = EstimatorInput(Frame(0.01 * k, m, k), np.zeros(m.size), robot.grippers(), previous=g,
                                          wrenches=robot.wrenches())
                    g = est.initialize(data) if g is None else est.update(data)
                assert g is not None
                pts = positions_at(robot.world.model, g, plan_points(robot.world.model, ctx.marker_s))[0]
                errs.append(float(np.linalg.norm(pts - m, axis=1).max() * 1e3))
            print(f"static {obj} {noise}: direct estimate, exact stiffness, max marker error of the integrated Γ̂0: "
                  f"{', '.join(f'{e:.1f}' for e in errs)} mm (seeds {seeds[0]}-{seeds[-1]})", flush=True)


def seeds_of(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    finals = [r["final_mm"] for r in rows]
    t1 = [r["time_to_1mm_s"] for r in rows if r["time_to_1mm_s"] is not None and math.isfinite(r["time_to_1mm_s"])]
    alpha = [r["stiffness"] for r in rows if r["stiffness"] is not None and math.isfinite(r["stiffness"])]
    return {
        "trials": len(rows), "below_1mm": sum(f < 1.0 for f in finals), "above_1mm": sum(not f < 1.0 for f in finals),
        "failed": sum(not f <= 3.0 for f in finals), "time_to_1mm_median_s": statistics.median(t1) if t1 else math.nan,
        "final_median_mm": statistics.median(finals), "stiffness_min": min(alpha, default=math.nan),
        "stiffness_max": max(alpha, default=math.nan), "snapped": sum(bool(r["snaps"]) for r in rows),
        "missing_wrenches": sum(r["missing_wrenches"] or 0 for r in rows),
    }


def fit_reference(obj: str) -> dict[str, Any] | None:
    try:
        return json.loads(BATTERY.read_text())["objects"][obj]["summary"]
    except (OSError, KeyError, ValueError):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="rubber_band,steel_cable,sheathed_cable")
    ap.add_argument("--noise", default="ft,franka")
    ap.add_argument("--seeds", default="0-34")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--estimator", default="force_torque")
    ap.add_argument("--tag", default="", help="name of this configuration in the results file")
    ap.add_argument("--results", type=Path, default=RESULTS, help="results file (merged into, default %(default)s)")
    ap.add_argument("overrides", nargs="*", help="run overrides shared by every trial")
    ap.add_argument("--static", action="store_true", help="only the still-scene accuracy of the direct estimate")
    a = ap.parse_args()
    if a.static:
        static_scene(a.objects.split(","), seeds_of(a.seeds))
        return
    seeds = seeds_of(a.seeds)
    ctx = mp.get_context("fork")  # the workers inherit the patch
    for obj in a.objects.split(","):
        for noise in a.noise.split(","):
            overrides = [f"object={obj}", f"estimator={a.estimator}", *NOISE[noise], *a.overrides]
            t0 = time.perf_counter()
            with ctx.Pool(a.jobs) as pool:
                rows = []
                for row in pool.imap_unordered(run_one, [(s, overrides) for s in seeds], chunksize=1):
                    rows.append(row)
                    print(f"    seed {row['seed']}: {row['status']} {row['final_mm']:.3f} mm, α {row['stiffness']:.2f}, "
                          f"{row['wall_s']:.0f} s", flush=True)
                rows.sort(key=lambda r: r["seed"])
            wall = time.perf_counter() - t0
            summ = summarize(rows) | {"wall_s": wall, "jobs": a.jobs, "seeds": a.seeds, "overrides": overrides}
            key = f"{a.tag or a.estimator}/{obj}/{noise}/{a.seeds}"
            results = json.loads(a.results.read_text()) if a.results.exists() else {}  # others may have written meanwhile
            results[key] = {"summary": summ, "trials": rows}
            ref = fit_reference(obj)
            print(f"{key}: below 1 mm {summ['below_1mm']}/{summ['trials']}, above {summ['above_1mm']} "
                  f"(failed {summ['failed']}), time to 1 mm {summ['time_to_1mm_median_s']:.2f} s, "
                  f"final median {summ['final_median_mm']:.3f} mm, α {summ['stiffness_min']:.2f}-{summ['stiffness_max']:.2f}, "
                  f"snapped {summ['snapped']}, wall {wall:.0f} s", flush=True)
            if ref is not None and a.seeds == "0-34":
                print(f"    reference fit (battery.json): below 1 mm {ref['trials'] - ref['above_1mm']}/{ref['trials']}, "
                      f"failed {ref['failed']}, time to 1 mm {ref['time_to_1mm_median_s']:.2f} s")
            a.results.parent.mkdir(parents=True, exist_ok=True)
            a.results.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
