"""Hardware-in-the-loop benchmark: ``python benchmarks/bench_hil.py [--sweep DIR] [--seeds 6,7,8]``.

Runs ``dloctl sweep battery=hil`` (bi-arm steel cable trials, each against its own ``dloctl twin`` on this
machine: franky-sim arms on libfranka's protocol, the cable, Motive over NatNet; robot=franka,
perception=optitrack, clock=realtime at 100 Hz), or reads an existing sweep (``--sweep``), and checks
issue #16's goals:

- mocap frame to twist command p99 <= 5 ms, measured three ways per cycle: from the frame's exposure
  (the perception's stamps: Motive's clock mapped to ours), from the twin's own send stamp of that frame
  (``mocap_sends.csv``: the twin's ``time.perf_counter`` just before ``sendto``, joined on Motive's frame
  number with the cycle's ``command_sent_s``, the loop's ``time.perf_counter`` once the arms' moves went out
  -- one monotonic clock, two processes), and from the cycle's read of the frame (the loop's own work);
- 100 Hz loop period jitter p99 <= 2 ms (|period - dt_s|, cycle 0 excluded); no overrun;
- every trial below 1 mm.

``--mocap-rate HZ`` runs the twins' Motive at HZ instead of its 120 Hz (a copy of battery=hil with
``--mocap-rate`` in its ``twin_args``): the wait of a frame for the next 100 Hz cycle is up to one mocap
period.

``--clock frame`` runs the same trials under ``clock=frame`` (a cycle starts when a mocap frame arrives,
docs/clock.md) with ``controller.dt_s`` = ``--dt-fraction`` (0.9) of the mocap period: the twin's run
overrides say ``clock=realtime`` and a battery's overrides cannot replace the twin's, so this driver starts
each trial's twin itself (:func:`dloctl.twin.process.start_twin`, the battery's ``twin_args``), runs
``dloctl run`` with the battery's overrides, the twin's with ``clock=frame``, and reads the trial and
the twin's send stamps exactly as a sweep lays them out. Under ``clock=frame`` the period jitter is
measured from the median period (the frame stream's; dt_s is only the shortest period allowed).

The reference measured in the same run: the twin's own send period (its stamps' spacing against
1 / mocap rate), i.e. how regular the stream the loop samples is. Results: printed, and written to
benchmarks/results/hil.json (hil_<HZ>hz.json with --mocap-rate, hil_frame_<HZ>hz[_dt<F>].json with --clock frame).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary
from dloctl.loop.runfiles import check_trial_dir, read_setup, trace_records

ROOT = Path(__file__).resolve().parents[1]
GOALS = {"frame_to_command_p99_ms": 5.0, "period_jitter_p99_ms": 2.0, "overruns": 0}


def _p(v: np.ndarray, q: float) -> float:
    return float(np.percentile(v, q)) if v.size else float("nan")


def _finite(values: list[float]) -> np.ndarray:
    """``values`` without their NaNs (a record's "not measured"), as an array."""
    return np.array([v for v in values if not math.isnan(v)], dtype=float)


def read_trial(trial: Path) -> tuple[TrialSummary, RunSetup, list[IterationRecord]]:
    """The trial's summary, setup and records (cycle 0 left out: the set-up's tail), through the checked
    readers (:mod:`dloctl.loop.runfiles`). Raises SystemExit naming what is wrong."""
    check = check_trial_dir(trial)
    setup = read_setup(trial / "setup.json")
    if check.summary is None or setup is None:
        raise SystemExit(f"{trial}: cannot read its run files ({'; '.join(check.problems) or 'setup.json does not check'})")
    return check.summary, setup, trace_records(check.rows)[1:]


def trial_figures(trial: Path, twin: Path) -> dict[str, Any]:
    summary, setup, rows = read_trial(trial)
    dt = setup.dt_s if setup.dt_s and not math.isnan(setup.dt_s) else 0.01
    frame_clock = setup.clock == "frame"
    sends_path = twin / "mocap_sends.csv"
    sends_arr = np.loadtxt(sends_path, delimiter=",", skiprows=1, ndmin=2) if sends_path.is_file() else np.zeros((0, 2))
    sends = {int(n): float(t) for n, t in sends_arr}

    # a frame counts once, in the first cycle that read it (a cycle re-reading it adds no new latency)
    first, seen = [], set()
    for r in rows:
        if r.frame_seq not in seen:
            seen.add(r.frame_seq)
            first.append(r)
    cyc = [r for r in first if not math.isnan(r.command_latency_ms) and not math.isnan(r.frame_age_s)]
    exposure = np.array([r.command_latency_ms for r in cyc])
    read = np.array([r.command_latency_ms - r.frame_age_s * 1e3 for r in cyc])
    twin_sent = np.array([(r.command_sent_s - sends[r.frame_number]) * 1e3 for r in first
                          if not math.isnan(r.command_sent_s) and r.frame_number in sends])
    periods = _finite([r.period_s for r in rows])
    ref_period = float(np.median(periods)) if frame_clock and periods.size else dt  # frame: the stream's period
    send_gaps = np.diff(sends_arr[:, 1]) * 1e3 if len(sends_arr) > 2 else np.zeros(0)
    rate = 1e3 / float(np.median(send_gaps)) if send_gaps.size else float("nan")
    skew = np.array([r.robot_status["command_skew_ms"] for r in rows
                     if r.robot_status.get("command_skew_ms") is not None], dtype=float)
    return {
        "status": summary.status, "final_mean_error_mm": summary.final_mean_error_mm,
        "initial_mean_error_mm": summary.initial_mean_error_mm, "wall_s": summary.wall_s, "cycles": len(rows) + 1,
        "overruns": int(sum(r.overrun for r in rows)),
        "period_jitter_p99_ms": _p(np.abs(periods - ref_period) * 1e3, 99), "period_median_ms": ref_period * 1e3,
        "new_frame_cycles": len(first), "frame_clock": frame_clock,
        "frame_to_command_from_exposure_p50_ms": _p(exposure, 50), "frame_to_command_from_exposure_p99_ms": _p(exposure, 99),
        "frame_to_command_from_twin_send_p50_ms": _p(twin_sent, 50), "frame_to_command_from_twin_send_p99_ms": _p(twin_sent, 99),
        "frame_to_command_from_read_p99_ms": _p(read, 99), "joined_cycles": int(twin_sent.size),
        "mocap_latency_p99_ms": _p(_finite([r.frame_latency_ms for r in rows]), 99), "command_skew_p99_ms": _p(skew, 99),
        "twin_send_rate_hz": rate,
        "twin_send_period_deviation_p99_ms": _p(np.abs(send_gaps - 1e3 / rate), 99) if send_gaps.size else float("nan"),
    }


def _key(override: str) -> str:
    return override.partition("=")[0].lstrip("+~")


def run_frame_trials(work: Path, seeds: list[int], mocap_rate: float, dt_fraction: float) -> Path:
    """battery=hil's trials under clock=frame (see the module docstring); returns the sweep-like directory."""
    from omegaconf import OmegaConf

    from dloctl.twin.process import start_twin

    conf = OmegaConf.load(ROOT / "conf" / "battery" / "hil.yaml")
    obj = str(conf.objects[0])
    sweep = work / "runs" / "sweeps" / f"hil_frame_{mocap_rate:g}hz_{obj}"
    dt_s = dt_fraction / mocap_rate
    for seed in seeds:
        name = f"trial_s{seed}"
        task = next(o.partition("=")[2] for o in conf.overrides if _key(o) == "task")
        twin_args = [f"object={obj}", f"task={task}", f"seed={seed}", *conf.twin_args, "--mocap-rate", f"{mocap_rate:g}"]
        print(f"{name}: starting dloctl twin {' '.join(twin_args)}", flush=True)
        twin = start_twin(twin_args, sweep / "twins" / name)
        try:
            theirs = ["clock=frame" if _key(o) == "clock" else str(o) for o in twin.info["overrides"]]
            keys = {_key(o) for o in theirs}
            ours = [str(o) for o in conf.overrides if _key(o) not in keys]  # the twin's win, as in a sweep
            cmd = [sys.executable, "-m", "dloctl.cli", "run", *ours, f"seed={seed}", *theirs, f"controller.dt_s={dt_s:.6g}",
                   f"hydra.run.dir={sweep / name}"]
            res = subprocess.run(cmd, cwd=work, env=dict(os.environ, MUJOCO_GL="disable"))
            print(f"{name}: dloctl run exit {res.returncode}", flush=True)
        finally:
            twin.stop()
    return sweep


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", type=Path, help="an existing battery=hil sweep directory (else one is run)")
    ap.add_argument("--seeds", default=None, help="seeds for the battery (default: the battery's)")
    ap.add_argument("--mocap-rate", type=float, default=None, help="the twins' Motive frame rate [Hz] (default: the twin's, 120)")
    ap.add_argument("--clock", choices=("realtime", "frame"), default="realtime",
                    help="the loop's clock: realtime (the battery, 100 Hz) or frame (a cycle per mocap frame)")
    ap.add_argument("--dt-fraction", type=float, default=0.9, help="--clock frame: controller.dt_s as a fraction of the mocap period")
    args = ap.parse_args()
    sweep = args.sweep
    if sweep is None and args.clock == "frame":
        from omegaconf import OmegaConf

        work = Path(tempfile.mkdtemp(prefix="bench_hil_frame_"))
        seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else [int(s) for s in OmegaConf.load(ROOT / "conf" / "battery" / "hil.yaml").seeds]
        sweep = run_frame_trials(work, seeds, args.mocap_rate or 120.0, args.dt_fraction)
    if sweep is None:
        work = Path(tempfile.mkdtemp(prefix="bench_hil_"))
        battery = "hil"
        if args.mocap_rate:  # battery=hil with the twins' Motive at another rate
            from omegaconf import OmegaConf

            conf = OmegaConf.load(ROOT / "conf" / "battery" / "hil.yaml")
            conf.twin_args = [*conf.twin_args, "--mocap-rate", f"{args.mocap_rate:g}"]
            battery = str(work / f"hil_{args.mocap_rate:g}hz.yaml")
            OmegaConf.save(conf, battery)
        cmd = [sys.executable, "-m", "dloctl.cli", "sweep", f"battery={battery}", "--no-report"]
        if args.seeds:
            cmd.append(f"seeds={args.seeds}")
        print("running:", " ".join(cmd), f"(in {work})", flush=True)
        res = subprocess.run(cmd, cwd=work, env=dict(os.environ, MUJOCO_GL="disable"))
        if res.returncode not in (0, 3):
            return res.returncode
        sweep = work / "runs" / "sweeps" / f"{Path(battery).stem}_steel_cable"
    trials = {}
    skipped = []
    for trial in sorted(p for p in sweep.glob("trial_s*") if (p / "summary.json").is_file() and ".partial-" not in p.name):
        if not (trial / "trace.jsonl").is_file() or not (trial / "setup.json").is_file():
            skipped.append(trial.name)  # an error before the loop (e.g. its twin did not start): no figures
            continue
        trials[trial.name] = trial_figures(trial, sweep / "twins" / trial.name)
    if skipped:
        print(f"without a trace (counted as not below 1 mm): {', '.join(skipped)}")
    if not trials:
        print(f"no finished trial in {sweep}")
        return 1
    numeric = [k for k, v in next(iter(trials.values())).items() if isinstance(v, float | int)]
    worst = {k: float(np.nanmax([t[k] for t in trials.values()])) if any(np.isfinite(t[k]) for t in trials.values()) else float("nan")
             for k in numeric}
    print(f"\n{'trial':10s} {'status':14s} {'final mm':>8s} {'jitter p99':>10s} {'overruns':>8s} {'exp->cmd p99':>12s} "
          f"{'send->cmd p50/p99':>18s} {'read->cmd p99':>13s} {'skew p99':>8s} {'twin send dev p99':>17s}")
    for name, t in trials.items():
        print(f"{name:10s} {t['status']:14s} {t['final_mean_error_mm']:8.3f} {t['period_jitter_p99_ms']:10.3f} {t['overruns']:8d} "
              f"{t['frame_to_command_from_exposure_p99_ms']:12.2f} {t['frame_to_command_from_twin_send_p50_ms']:8.2f}/"
              f"{t['frame_to_command_from_twin_send_p99_ms']:<9.2f} {t['frame_to_command_from_read_p99_ms']:13.2f} "
              f"{t['command_skew_p99_ms']:8.3f} {t['twin_send_period_deviation_p99_ms']:17.3f}")
    below = sum(1 for t in trials.values() if t["final_mean_error_mm"] < 1.0)
    total = len(trials) + len(skipped)
    verdicts = {
        "frame_to_command_p99_ms (from the twin's send stamp)": (worst["frame_to_command_from_twin_send_p99_ms"], GOALS["frame_to_command_p99_ms"]),
        "frame_to_command_p99_ms (from the cycle's read)": (worst["frame_to_command_from_read_p99_ms"], GOALS["frame_to_command_p99_ms"]),
        "period_jitter_p99_ms": (worst["period_jitter_p99_ms"], GOALS["period_jitter_p99_ms"]),
        "overruns": (sum(t["overruns"] for t in trials.values()), GOALS["overruns"]),
    }
    print()
    for name, (value, goal) in verdicts.items():
        print(f"{name:55s} {value:9.3f}  goal <= {goal:g}: {'met' if value <= goal else 'MISSED'}")
    print(f"{'trials below 1 mm':55s} {below}/{total}  goal all: {'met' if below == total else 'MISSED'}")
    print(f"reference: the twin's Motive stream at {worst['twin_send_rate_hz']:.1f} Hz, send period deviation p99 "
          f"{worst['twin_send_period_deviation_p99_ms']:.3f} ms (its own stamps)")
    if args.clock == "frame":
        fraction = "" if args.dt_fraction == 0.9 else f"_dt{args.dt_fraction:g}"
        out = ROOT / "benchmarks" / "results" / f"hil_frame_{args.mocap_rate or 120.0:g}hz{fraction}.json"
    else:
        out = ROOT / "benchmarks" / "results" / (f"hil_{args.mocap_rate:g}hz.json" if args.mocap_rate else "hil.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"sweep": str(sweep), "goals": GOALS, "trials": trials,
                               "verdicts": {k: {"value": v, "goal": g, "met": v <= g} for k, (v, g) in verdicts.items()},
                               "below_1mm": f"{below}/{total}", "without_trace": skipped}, indent=1))
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
