"""Benchmark: what ``controller.response`` (dloctl.control.response) costs per cycle, in IVPs of the same run.

    python benchmarks/bench_response.py [--cycles 3000] [--out FILE]

Fills a window (200 readings, two arms, 4 and 8 markers) by a random walk of the grippers on a linear
plant, then times :meth:`ResponseMap.observe` + :meth:`ResponseMap.fit` per cycle in two regimes: the
model's map right (τ at its floor, weight 0: no ridge solve, the law keeps the model's Jacobian — the
default batteries' usual cycle) and wrong (weight 1: the ridge solve and the learned map). The unit is
one IVP (:func:`dloctl.rod.ivp.positions_at`, the steel cable's model on 100 segments, 4 points + the
end) timed in the same run, interleaved. The issue's budget: "a few small matrix updates per cycle, not
more model integrations" — the figure printed is that cost in IVPs. Writes benchmarks/results/response.json
(or --out).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from bench_loop import compose_run, ivp_timer  # noqa: E402  # the same IVP unit as bench_loop's rows

from dloctl.config import ResponseConfig, build_model  # noqa: E402
from dloctl.contracts import Pose  # noqa: E402
from dloctl.control.response import ResponseMap  # noqa: E402
from dloctl.rod import Gamma0  # noqa: E402
from dloctl.rod.so3 import exp_so3  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
L = 0.8  # object length [m]


def ivp_probe() -> Callable[[], int]:
    """One IVP timed [ns] (``bench_loop.ivp_timer``: the steel cable's model on 100 segments, 4 points +
    the end, the third of three calls in a row) at a bent state."""
    model = build_model(compose_run("object=steel_cable").object)
    return ivp_timer(model, Gamma0(p0=np.zeros(3), R0=np.eye(3), n0=np.array([0.0, 0.0, 0.5]), m0=np.array([0.02, 0.0, 0.0])))


def run(n_markers: int, wrong: bool, cycles: int, probe: Callable[[], int]) -> dict[str, float]:
    rng = np.random.default_rng(0)
    n_y, n_u = 3 * n_markers, 12
    su = np.tile(np.array([L] * 3 + [1.0] * 3), 2)
    J_true = rng.normal(0.0, 0.5, (n_y, n_u)) * L / su
    J_model = J_true + (rng.normal(0.0, 0.5, (n_y, n_u)) * L / su if wrong else 0.0)
    rm = ResponseMap(ResponseConfig(), arms=2, n_markers=n_markers, length=L)
    poses = [Pose(np.array([0.0, 0.0, 0.5]), np.eye(3)), Pose(np.array([0.6, 0.0, 0.5]), np.eye(3))]
    u = np.zeros(n_u)
    y0 = rng.normal(0.0, 0.1, n_y)
    fit_ns, ivp_ns = [], []
    for k in range(cycles + rm.c.window):
        y = (y0 + J_true @ u + rng.normal(0.0, 2e-4, n_y)).reshape(n_markers, 3)
        a = time.perf_counter_ns()
        rm.observe(poses, y, seq=k)
        rm.fit(J_model)
        b = time.perf_counter_ns()
        ivp_ns.append(probe())
        if k >= rm.c.window:
            fit_ns.append(b - a)
        step = rng.normal(0.0, 3e-4, n_u) - 0.05 * u
        u = u + step
        poses = [Pose(g.p + step[6 * i:6 * i + 3], exp_so3(step[6 * i + 3:6 * i + 6]) @ g.R) for i, g in enumerate(poses)]
    fit_us = float(np.median(fit_ns)) * 1e-3
    ivp_us = float(np.median(ivp_ns)) * 1e-3
    return {"markers": n_markers, "model_right": not wrong, "weight": rm.weight, "samples": rm.samples,
            "observe_fit_us": fit_us, "ivp_us": ivp_us, "ivps": fit_us / ivp_us}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "response.json"))
    args = ap.parse_args()
    probe = ivp_probe()
    for _ in range(200):
        probe()  # compiled and warm
    rows = [run(n, wrong, args.cycles, probe) for n in (4, 8) for wrong in (False, True)]
    for r in rows:
        print(f"{r['markers']} markers, model map {'right' if r['model_right'] else 'wrong'} (weight {r['weight']:.0f}, "
              f"{r['samples']} readings): observe + fit {r['observe_fit_us']:.1f} us = {r['ivps']:.2f} IVPs "
              f"(one IVP {r['ivp_us']:.1f} us)")
    Path(args.out).write_text(json.dumps({"host": platform.node(), "python": platform.python_version(), "rows": rows}, indent=1) + "\n")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
