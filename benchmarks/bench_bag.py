"""Bag benchmarks: ``python benchmarks/bench_bag.py`` (``--quick``: shorter runs).

1. Recording cost on the loop's thread at 100 Hz, 4 markers, 2 arms (goal <= 50 us per cycle): a loop
   paced at 100 Hz whose cycle is a fixed ~0.7 ms of numpy work (the size of the real control cycle)
   hands every record to the bag sink (``BagSink.on_iteration``, with its writer process as a run uses
   it). Figures: the call's time, and how much longer the cycle's own work takes while the sink's feeder
   thread runs (the GIL it takes), against the same loop without a bag; reference: the run directory's
   trace writer (``RunWriter.on_iteration``) in the same run; and the same with the writer as a thread of
   the loop's process.
2. Keeping up at 1 kHz: the same records handed over at 1 kHz for a few seconds; dropped records (goal
   0) and how long the writer needs after the last one; the writer thread's throughput unpaced.
3. Replay of a 60 s recording (``dloctl replay`` with the recording's own config, default estimator)
   against real time (goal >= 20x): a simulated steel_cable bi-arm run of 60 s loop time recorded with
   ``record=mcap`` (tolerance out of reach, so it runs the full minute), then replayed.
4. Bag size per minute of that recording (and its trace.jsonl beside it).

Results are printed and written to benchmarks/results/bag.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from dloctl.loop.records import TrialSummary
from dloctl.loop.runfiles import read_summary

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _record(k: int, rng: np.random.Generator) -> Any:
    from dloctl.loop.records import IterationRecord

    def v(*shape: int) -> list[Any]:
        return rng.normal(size=shape).tolist()

    return IterationRecord(
        iteration=k, time_s=0.01 * k, wall_s=0.01 * k, errors_mm=v(4), mean_error_mm=1.0, max_error_mm=2.0, gamma_hat=v(12),
        gamma_next=v(12), grippers=v(2, 6), targets=v(2, 6), commands=v(2, 6), sigma_min=1e-3, cosine=0.99, gain=0.05,
        timing_ms={"perception": 0.01, "estimation": 0.2, "jacobian": 0.15, "law": 0.1, "robot": 0.7, "cycle": 1.2},
        markers=v(4, 3), model_points=v(4, 3), frame_seq=k + 1, fold_margin=0.02, stiffness_scale=2.0, period_s=0.01,
        wrenches=v(2, 6),
    )


def _work(a: np.ndarray) -> float:
    """~0.7 ms of numpy work holding the GIL in small pieces, like the control cycle's Python + numba mix."""
    s = 0.0
    for _ in range(60):
        s += float((a @ a).sum())
    return s


def _paced(rate_hz: float, n: int, records: list[Any], sink: Any, work: bool) -> tuple[list[float], list[float]]:
    """(time of each sink call [s], time of each cycle's work [s]) of a loop paced at ``rate_hz``."""
    a = np.random.default_rng(0).normal(size=(24, 24))
    calls, works = [], []
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    for k in range(n):
        if work:
            t0 = time.perf_counter()
            _work(a)
            works.append(time.perf_counter() - t0)
        if sink is not None:
            t1 = time.perf_counter()
            sink.on_iteration(records[k % len(records)])
            calls.append(time.perf_counter() - t1)
        t_next += period
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    return calls, works


def _q(xs: list[float], q: float) -> float:
    return float(np.quantile(np.asarray(xs), q)) if xs else math.nan


def _children_cpu() -> float:
    """CPU seconds (user + system) of this process's reaped children."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def bench_recording(quick: bool) -> dict[str, Any]:
    from dloctl.bag.sink import BagSink
    from dloctl.loop.sinks import RunWriter

    rng = np.random.default_rng(1)
    records = [_record(k, rng) for k in range(200)]
    setup = {"target": rng.normal(size=(4, 3)).tolist(), "arms": 2}
    n = 300 if quick else 1000
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        _paced(100.0, 50, records, None, True)  # warm-up
        _, work_ref = _paced(100.0, n, records, None, True)
        sink = BagSink(Path(tmp) / "bag100", "mcap", process=True)  # as a run records
        sink.on_start(setup)
        time.sleep(2.0)  # the writer process starts (imports) before the measured loop
        calls, work_bag = _paced(100.0, n, records, sink, True)
        sink.close()
        thread_sink = BagSink(Path(tmp) / "bag100t", "mcap")  # the in-process writer thread, for comparison
        thread_sink.on_start(setup)
        calls_t, work_t = _paced(100.0, n, records, thread_sink, True)
        thread_sink.close()
        writer = RunWriter(Path(tmp) / "run")
        writer.on_start({"object": "bench"})
        calls_trace, _ = _paced(100.0, n, records, writer, False)
        writer.on_end(__import__("dloctl.loop.records", fromlist=["TrialSummary"]).TrialSummary("converged", "", n, 0, 0, 0, None, 0, 0))
        extra = statistics.median(work_bag) - statistics.median(work_ref)
        out["100hz"] = {
            "cycles": n, "on_iteration_median_us": _q(calls, 0.5) * 1e6, "on_iteration_p99_us": _q(calls, 0.99) * 1e6,
            "cycle_work_median_us": statistics.median(work_bag) * 1e6, "cycle_work_without_bag_median_us": statistics.median(work_ref) * 1e6,
            "cycle_work_extra_median_us": extra * 1e6,
            "loop_thread_cost_us": (_q(calls, 0.5) + max(extra, 0.0)) * 1e6,
            "reference_trace_writer_median_us": _q(calls_trace, 0.5) * 1e6, "dropped": sink.dropped,
            "thread_writer_on_iteration_median_us": _q(calls_t, 0.5) * 1e6,
            "thread_writer_cycle_work_extra_median_us": (statistics.median(work_t) - statistics.median(work_ref)) * 1e6,
        }
        # 1 kHz: no work, the records as fast as a 1 kHz loop hands them over
        n1k = 2000 if quick else 5000
        sink = BagSink(Path(tmp) / "bag1k", "mcap", process=True)
        sink.on_start(setup)
        time.sleep(2.0)
        calls1k, _ = _paced(1000.0, n1k, records, sink, False)
        t_last = time.perf_counter()
        backlog = sink.queue.qsize()
        sink.close()
        lag = time.perf_counter() - t_last
        out["1khz"] = {"records": n1k, "dropped": sink.dropped, "queue_backlog_at_end": backlog, "drain_after_last_s": lag,
                       "on_iteration_median_us": _q(calls1k, 0.5) * 1e6}
        # unpaced throughput of the writer thread
        cpu0 = _children_cpu()
        sink = BagSink(Path(tmp) / "bagmax", "mcap", queue_size=n1k + 10, process=True)
        sink.on_start(setup)
        time.sleep(2.0)
        t0 = time.perf_counter()
        cpu_start = resource.getrusage(resource.RUSAGE_SELF)
        for k in range(n1k):
            sink.on_iteration(records[k % len(records)])
        sink.close()
        wall = time.perf_counter() - t0
        cpu_end = resource.getrusage(resource.RUSAGE_SELF)
        out["writer_records_per_s"] = n1k / wall
        # CPU time per record of the writer process (start-up included) and of the feeder in this one:
        # what the figures are on a machine that gives the writer a core
        out["writer_process_cpu_us_per_record"] = (_children_cpu() - cpu0) / n1k * 1e6
        out["feeder_cpu_us_per_record"] = ((cpu_end.ru_utime + cpu_end.ru_stime) - (cpu_start.ru_utime + cpu_start.ru_stime)) / n1k * 1e6
    return out


def _summary(run_dir: Path) -> TrialSummary:
    """``run_dir``'s summary, typed (:func:`dloctl.loop.runfiles.read_summary`); exits naming what is wrong."""
    summary, problems, _ = read_summary(run_dir / "summary.json")
    if summary is None:
        raise SystemExit(f"{run_dir}: {'; '.join(problems) or 'no summary.json'}")
    return summary


def bench_replay(quick: bool) -> dict[str, Any]:
    """Record a simulated run of 60 s loop time with record=mcap, replay it, sizes per minute."""
    duration = 10.0 if quick else 60.0
    env = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", str(Path.home() / ".cache/dloctl/numba"))}
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "dloctl.cli", "run", "record=mcap", "ui=none", f"task.timeout_s={duration}",
               "task.tolerance_mm=0.001", f"task.stall_s={duration + 10}", f"task.max_iterations={int(duration * 100) + 10}",
               f"hydra.run.dir={run}"]
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, env=env, check=False, stdout=subprocess.DEVNULL)
        record_wall = time.perf_counter() - t0
        summary = _summary(run)
        bag_bytes = sum(f.stat().st_size for f in (run / "rosbag").iterdir())
        trace_bytes = (run / "trace.jsonl").stat().st_size
        minutes = summary.duration_s / 60.0
        t0 = time.perf_counter()
        cpu0 = _children_cpu()
        proc = subprocess.run([sys.executable, "-m", "dloctl.cli", "replay", str(run / "rosbag"), "ui=none",
                               f"hydra.run.dir={Path(tmp) / 'replay'}"], cwd=ROOT, env=env, check=False,
                              capture_output=True, text=True)
        replay_wall = time.perf_counter() - t0
        replay_cpu = _children_cpu() - cpu0
        rsum = _summary(Path(tmp) / "replay")
        r_cycles = rsum.iterations
        compute_hz = rsum.compute_rate_hz if math.isfinite(rsum.compute_rate_hz) else None  # null in the results when unmeasured
        total = json.loads((Path(tmp) / "replay" / "replay.json").read_text())
    return {
        "recording": {"loop_time_s": summary.duration_s, "iterations": summary.iterations, "wall_s": summary.wall_s,
                      "command_wall_s": record_wall, "status": summary.status},
        "replay": {"loop_wall_s": rsum.wall_s, "command_wall_s": replay_wall, "cycles": total["cycles_replayed"],
                   "speed_vs_real_time_loop": summary.duration_s / rsum.wall_s,
                   "speed_vs_real_time_command": summary.duration_s / replay_wall, "exit": proc.returncode,
                   "command_diff_max": total["command_diff_max"], "identical_cycles": total["identical_cycles"],
                   "compute_rate_hz": compute_hz, "load_average_1min": os.getloadavg()[0],
                   "command_cpu_s": replay_cpu, "speed_vs_real_time_cpu": summary.duration_s / replay_cpu,
                   "loop_cpu_estimate_s": r_cycles / compute_hz if compute_hz else None},
        "size": {"bag_mb_per_min": bag_bytes / 1e6 / minutes, "trace_jsonl_mb_per_min": trace_bytes / 1e6 / minutes,
                 "bag_bytes": bag_bytes, "trace_bytes": trace_bytes},
    }


def print_replay(rep: dict[str, Any]) -> None:
    """Sections 3 and 4 as printed lines."""
    r, s = rep["replay"], rep["size"]
    print(f"replay of a {rep['recording']['loop_time_s']:.0f} s recording ({r['cycles']} cycles): loop {r['loop_wall_s']:.2f} s wall ="
          f" {r['speed_vs_real_time_loop']:.1f}x real time, whole command {r['command_wall_s']:.2f} s = {r['speed_vs_real_time_command']:.1f}x"
          f" (goal >= 20x: {'met' if r['speed_vs_real_time_loop'] >= 20 else 'missed'}); largest twist difference {r['command_diff_max']:.2g},"
          f" {r['identical_cycles']} of {r['cycles']} cycles identical; load average {r['load_average_1min']:.1f}")
    print(f"  CPU time of the whole replay command {r['command_cpu_s']:.1f} s = {r['speed_vs_real_time_cpu']:.1f}x real time per CPU second;"
          f" the loop's compute alone (cycles / compute rate {r['compute_rate_hz']:.0f} Hz) {r['loop_cpu_estimate_s']:.1f} s ="
          f" {rep['recording']['loop_time_s'] / r['loop_cpu_estimate_s']:.1f}x")
    print(f"  reference: recording it took {rep['recording']['wall_s']:.2f} s of loop wall (with the simulated plant)")
    print(f"bag size: {s['bag_mb_per_min']:.2f} MB per minute at 100 Hz (trace.jsonl {s['trace_jsonl_mb_per_min']:.2f} MB per minute)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--replay-only", action="store_true", help="sections 3 and 4 only (record and replay the 60 s run)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "bag.json")
    args = ap.parse_args()
    if args.replay_only:
        rep = bench_replay(args.quick)
        print_replay(rep)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({**rep, "quick": args.quick}, indent=2))
        return 0
    rec = bench_recording(args.quick)
    h = rec["100hz"]
    print("recording on the loop's thread, 100 Hz, 4 markers, 2 arms:")
    print(f"  BagSink.on_iteration       median {h['on_iteration_median_us']:7.1f} us   p99 {h['on_iteration_p99_us']:7.1f} us")
    print(f"  cycle work with the writer median {h['cycle_work_median_us']:7.1f} us   without a bag {h['cycle_work_without_bag_median_us']:7.1f} us"
          f"   extra {h['cycle_work_extra_median_us']:+6.1f} us")
    print(f"  loop-thread cost           {h['loop_thread_cost_us']:7.1f} us / cycle (goal <= 50 us: {'met' if h['loop_thread_cost_us'] <= 50 else 'missed'})"
          f"   reference RunWriter.on_iteration {h['reference_trace_writer_median_us']:.1f} us"
          f" (ratio {h['reference_trace_writer_median_us'] / h['on_iteration_median_us']:.1f}x)")
    print(f"  (writer thread in the loop's process instead: on_iteration {h['thread_writer_on_iteration_median_us']:.1f} us,"
          f" cycle work extra {h['thread_writer_cycle_work_extra_median_us']:+.1f} us)")
    k = rec["1khz"]
    print(f"1 kHz: {k['records']} records, {k['dropped']} dropped, backlog {k['queue_backlog_at_end']} at the end, drained "
          f"{k['drain_after_last_s'] * 1e3:.0f} ms after the last (goal: keeps up, 0 dropped: {'met' if k['dropped'] == 0 else 'missed'});"
          f" writer unpaced {rec['writer_records_per_s']:.0f} records/s")
    print(f"  CPU per record: writer process {rec['writer_process_cpu_us_per_record']:.0f} us (start-up included) ="
          f" {1e6 / rec['writer_process_cpu_us_per_record']:.0f} records per CPU second; feeder in the loop's process"
          f" {rec['feeder_cpu_us_per_record']:.0f} us (the loop thread's puts included)")
    rep = bench_replay(args.quick)
    print_replay(rep)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"recording": rec, **rep, "quick": args.quick}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
