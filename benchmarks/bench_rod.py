"""Rod benchmarks: the compiled IVP and warm clamped-clamped solve against plain scipy, and JIT cost.

    python benchmarks/bench_rod.py [--quick]

Prints, side by side with a reference measured in the same run: one IVP at 100 segments (median us,
single thread) vs scipy ``solve_ivp`` DOP853 at rtol 1e-10 on the same ODE; a warm-started
clamped-clamped solve (end pose moved ~1 mm from a previous equilibrium, with and without the
stability test) vs the same shooting with ``scipy.optimize.least_squares`` over the scipy IVP; the
first-call JIT cost in a fresh subprocess with an empty and with a warm NUMBA_CACHE_DIR. Results go to
benchmarks/results/rod.json.

The case is docs/physics.md's rubber band (L = 0.5 m, r = 5 mm, E = 3.2 MPa, nu = 0.5, rho = 1100 kg/m^3,
ends clamped horizontally 0.45 m apart): its sag curves up to ~6 1/m, a realistic controller load.
"""

from __future__ import annotations

import os

# Single thread for every library, set before numpy/numba are imported.
for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402  # after the thread settings above
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

from dloctl.rod import Gamma0, RodModel, integrate, kernels, solve_clamped_clamped  # noqa: E402
from dloctl.rod.so3 import exp_so3, log_so3  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference import _rhs as reference_rhs  # noqa: E402  # the benchmarks' one scipy reference

RESULTS = Path(__file__).resolve().parent / "results" / "rod.json"
GOAL_IVP_US = 40.0
GOAL_WARM_CC_US = 1000.0
SCIPY_RTOL = 1e-10
SCIPY_ATOL = 1e-12
HORIZONTAL = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # local z -> world x


# ------------------------------------------------------------------------------------ scipy reference
def scipy_rhs(model: RodModel) -> Callable[[float, np.ndarray], np.ndarray]:
    """Right-hand side of paper eq. (1) for a homogeneous rod, state [p, R (row-major), n, m] (18,):
    the plain-numpy one of ``benchmarks/reference.py``, bound to the model's constants."""
    args = (1.0 / model.shear_stiffness[0], 1.0 / model.bending_stiffness[0], model.rest_strain[0],
            model.rest_curvature[0], model.linear_density[0] * model.gravity, model.distributed_moment)

    def rhs(s: float, y: np.ndarray) -> np.ndarray:
        return reference_rhs(s, y, *args)

    return rhs


def scipy_end(model: RodModel, rhs: Callable[[float, np.ndarray], np.ndarray], gamma0: Gamma0) -> np.ndarray:
    y0 = np.concatenate([gamma0.p0, gamma0.R0.ravel(), gamma0.n0, gamma0.m0])
    sol = solve_ivp(rhs, (0.0, model.length), y0, method="DOP853", rtol=SCIPY_RTOL, atol=SCIPY_ATOL)
    return sol.y[:, -1]


def scipy_clamped_clamped(
    model: RodModel,
    rhs: Callable[[float, np.ndarray], np.ndarray],
    start: tuple[np.ndarray, np.ndarray],
    end: tuple[np.ndarray, np.ndarray],
    guess: Gamma0,
) -> tuple[Gamma0, float, int]:
    """The same shooting as dloctl's: unknowns (n0, m0) scaled by EI/L^2 and EI/L, residual
    ((p(L) - pL) / L, log(RL^T R(L))), Levenberg-Marquardt (MINPACK) with a forward-difference
    Jacobian, from the previous equilibrium. Returns (Γ0, residual norm, IVP count)."""
    L, ei = model.length, model.characteristic_bending
    scale = np.array([ei / L**2] * 3 + [ei / L] * 3)
    (p0, R0), (pL, RL) = start, end

    ivps = 0

    def residual(x: np.ndarray) -> np.ndarray:
        nonlocal ivps
        ivps += 1  # least_squares' nfev leaves out the Jacobian's evaluations
        y = scipy_end(model, rhs, Gamma0(p0, R0, x[:3] * scale[:3], x[3:] * scale[3:]))
        return np.concatenate([(y[0:3] - pL) / L, log_so3(RL.T @ y[3:12].reshape(3, 3))])

    x0 = np.concatenate([guess.n0, guess.m0]) / scale
    # stop at the same 1e-10 residual dloctl uses (ftol relative to |r|^2; xtol on the scaled unknowns)
    sol = least_squares(residual, x0, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-14)
    x = sol.x
    return Gamma0(p0, R0, x[:3] * scale[:3], x[3:] * scale[3:]), float(np.linalg.norm(sol.fun)), ivps


# ------------------------------------------------------------------------------------------ timing
def median_us(fn: Callable[[], object], reps: int, warmup: int = 3) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    t = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter_ns()
        fn()
        t[i] = time.perf_counter_ns() - t0
    t /= 1e3
    return {
        "median_us": float(np.median(t)),
        "p10_us": float(np.percentile(t, 10)),
        "p90_us": float(np.percentile(t, 90)),
        "reps": reps,
    }


def bench_ivp(model: RodModel, gamma0: Gamma0, reps: int, scipy_reps: int) -> dict[str, Any]:
    g = model.grid
    pe, ne, me, Re = np.empty(3), np.empty(3), np.empty(3), np.empty((3, 3))
    full = median_us(lambda: integrate(model, gamma0), reps)
    end_only = median_us(
        lambda: kernels.integrate_end(gamma0.p0, gamma0.R0, gamma0.n0, gamma0.m0, g.h, g.packed, pe, Re, ne, me), reps
    )
    rhs = scipy_rhs(model)
    ref = median_us(lambda: scipy_end(model, rhs, gamma0), scipy_reps, warmup=1)
    y = scipy_end(model, rhs, gamma0)
    shape = integrate(model, gamma0)
    return {
        "segments": g.n,
        "integrate": full,
        "integrate_end_kernel": end_only,
        "scipy_dop853": ref,
        "ratio_scipy_over_integrate": ref["median_us"] / full["median_us"],
        "tip_difference_m": float(np.linalg.norm(shape.p[-1] - y[0:3])),
    }


def bench_warm_dloctl(
    model: RodModel,
    start: tuple[np.ndarray, np.ndarray],
    targets: list[tuple[np.ndarray, np.ndarray]],
    guess: Gamma0,
    stability: bool,
    reps: int,
) -> dict[str, float]:
    """Median time of warm solves cycling through ``targets``, each from ``guess``."""
    queue = iter(targets * (reps // len(targets) + 2))
    iterations: list[int] = []

    def solve() -> None:
        shape = solve_clamped_clamped(model, start, next(queue), guess=guess, check_stability=stability)
        iterations.append(shape.iterations)

    out = median_us(solve, reps)
    out["median_iterations"] = float(np.median(iterations))
    return out


def bench_warm_cc(model: RodModel, reps: int, scipy_reps: int, seed: int = 0) -> dict[str, Any]:
    start = (np.zeros(3), HORIZONTAL)
    end = (np.array([0.45, 0.0, 0.0]), HORIZONTAL)
    base = solve_clamped_clamped(model, start, end)
    rng = np.random.default_rng(seed)

    def moved() -> tuple[np.ndarray, np.ndarray]:
        # ~1 mm: a 1 mm translation in a random direction and a 2 mrad rotation (1 mm at 0.5 m)
        d = rng.normal(size=3)
        w = rng.normal(size=3)
        return end[0] + 1e-3 * d / np.linalg.norm(d), exp_so3(2e-3 * w / np.linalg.norm(w)) @ end[1]

    targets = [moved() for _ in range(max(reps, scipy_reps))]
    out: dict[str, Any] = {"base_iterations": base.iterations}
    for label, stability in (("dloctl_no_stability", False), ("dloctl_with_stability", True)):
        out[label] = bench_warm_dloctl(model, start, targets, base.gamma0, stability, reps)
    rhs = scipy_rhs(model)
    residuals, ivps, times, gaps = [], [], [], []
    for target in targets[:scipy_reps]:
        t0 = time.perf_counter_ns()
        g0, res, nfev = scipy_clamped_clamped(model, rhs, start, target, base.gamma0)
        times.append((time.perf_counter_ns() - t0) / 1e3)
        residuals.append(res)
        ivps.append(nfev)
        ours = solve_clamped_clamped(model, start, target, guess=base.gamma0, check_stability=False)
        gaps.append(float(np.linalg.norm(integrate(model, g0).p - ours.p, axis=1).max()))
    out["scipy_least_squares"] = {
        "median_us": float(np.median(times)),
        "reps": scipy_reps,
        "median_ivps": float(np.median(ivps)),
        "max_residual": float(np.max(residuals)),
    }
    out["shape_difference_max_m"] = float(np.max(gaps))
    for label in ("dloctl_no_stability", "dloctl_with_stability"):
        out[f"ratio_scipy_over_{label}"] = out["scipy_least_squares"]["median_us"] / out[label]["median_us"]
    return out


_JIT_PROBE = """
import json, time
t0 = time.perf_counter()
import numpy as np
from dloctl.rod import Gamma0, RodModel, integrate, solve_clamped_clamped
t1 = time.perf_counter()
R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
m = RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, 1100.0)
integrate(m, Gamma0(np.zeros(3), R))
t2 = time.perf_counter()
solve_clamped_clamped(m, (np.zeros(3), R), (np.array([0.45, 0.0, 0.0]), R))
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_integrate_s": t2 - t1, "first_cc_solve_s": t3 - t2, "total_s": t3 - t0}))
"""


def bench_jit() -> dict[str, Any]:
    """First-call cost in fresh interpreters: an empty NUMBA_CACHE_DIR (compiles everything), then the
    same directory again (loads the cache). The first CC solve includes its own work (~10-20 ms).
    Wall times, plus the child's CPU time, which a busy machine does not inflate."""
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="dloctl-numba-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold_cache", "warm_cache"):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            proc = subprocess.run(
                [sys.executable, "-c", _JIT_PROBE], env=env, capture_output=True, text=True, check=True
            )
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            out[label] = json.loads(proc.stdout.strip().splitlines()[-1])
            out[label]["cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return out


# ------------------------------------------------------------------------------------------ report
def verdict(value_us: float, goal_us: float) -> str:
    return "meets goal" if value_us <= goal_us else "MISSES goal"


def report(res: dict[str, Any]) -> None:
    ivp, cc, jit = res["ivp"], res["warm_cc"], res["jit"]
    print(
        f"dloctl rod benchmarks — {res['machine']['cpu']}, 1 thread, numba {res['machine']['numba']}, "
        f"scipy {res['machine']['scipy']}, load average {res['load_average_at_start']:.1f} at start"
    )
    print()
    hdr = f"{'case':44s} {'dloctl':>12s} {'scipy ref':>12s} {'ratio':>8s}   goal"
    print(hdr)
    print("-" * len(hdr))
    ref = ivp["scipy_dop853"]["median_us"]
    print(
        f"{'IVP, 100 segments: integrate() full shape':44s} {ivp['integrate']['median_us']:10.1f}us "
        f"{ref:10.0f}us {ref / ivp['integrate']['median_us']:7.0f}x   <= {GOAL_IVP_US:.0f} us: "
        f"{verdict(ivp['integrate']['median_us'], GOAL_IVP_US)}"
    )
    print(
        f"{'IVP, 100 segments: end state only (kernel)':44s} {ivp['integrate_end_kernel']['median_us']:10.1f}us "
        f"{ref:10.0f}us {ref / ivp['integrate_end_kernel']['median_us']:7.0f}x   <= {GOAL_IVP_US:.0f} us: "
        f"{verdict(ivp['integrate_end_kernel']['median_us'], GOAL_IVP_US)}"
    )
    sref = cc["scipy_least_squares"]["median_us"]
    for label, name in (
        ("dloctl_no_stability", "warm CC solve, ~1 mm move, no stability"),
        ("dloctl_with_stability", "warm CC solve, ~1 mm move, with stability"),
    ):
        v = cc[label]["median_us"]
        print(
            f"{name:44s} {v:10.0f}us {sref:10.0f}us {sref / v:7.0f}x   <= {GOAL_WARM_CC_US:.0f} us: "
            f"{verdict(v, GOAL_WARM_CC_US)}"
        )
    print()
    print(f"IVP: scipy DOP853 rtol {SCIPY_RTOL:g} vs 100-segment RKMK4, tip difference {ivp['tip_difference_m']:.2e} m")
    print(
        f"warm CC: dloctl {cc['dloctl_no_stability']['median_iterations']:.0f} LM iterations (median), "
        f"scipy least_squares {cc['scipy_least_squares']['median_ivps']:.0f} IVPs, max residual "
        f"{cc['scipy_least_squares']['max_residual']:.1e}; shapes agree to {cc['shape_difference_max_m']:.1e} m"
    )
    for label in ("cold_cache", "warm_cache"):
        j = jit[label]
        print(
            f"first call, {label.replace('_', ' ')}: import {j['import_s']:.2f} s, first integrate "
            f"{j['first_integrate_s']:.2f} s, first CC solve {j['first_cc_solve_s']:.2f} s, total {j['total_s']:.2f} s "
            f"wall / {j['cpu_s']:.2f} s CPU"
        )
    print(f"\nresults written to {RESULTS.relative_to(Path.cwd()) if RESULTS.is_relative_to(Path.cwd()) else RESULTS}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    args = parser.parse_args()
    reps, scipy_reps, cc_reps, cc_scipy_reps = (200, 3, 30, 2) if args.quick else (3000, 30, 300, 8)
    model = RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, 1100.0)
    base = solve_clamped_clamped(model, (np.zeros(3), HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL))
    res: dict[str, Any] = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "numba": numba.__version__,
            "threads": 1,
        },
        "case": "rubber band L=0.5 r=5mm E=3.2MPa nu=0.5 rho=1100, clamped-clamped 0.45 m apart (sag Γ0)",
        "goals_us": {"ivp": GOAL_IVP_US, "warm_cc": GOAL_WARM_CC_US},
        "load_average_at_start": os.getloadavg()[0],
    }
    try:
        with open("/proc/cpuinfo") as fh:
            names = [line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")]
        if names:
            res["machine"]["cpu"] = names[0]
    except OSError:
        pass
    res["ivp"] = bench_ivp(model, base.gamma0, reps, scipy_reps)
    res["warm_cc"] = bench_warm_cc(model, cc_reps, cc_scipy_reps)
    res["jit"] = bench_jit()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    report(res)


if __name__ == "__main__":
    main()
