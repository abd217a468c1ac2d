"""Loop benchmarks: one command, ``python benchmarks/bench_loop.py`` (``--quick`` for a smoke run).

For every default object (conf/object/*.yaml, composed by Hydra exactly as ``dloctl run`` does), it
measures, with the reference measured in the same run and the ratio reference / figure:

- one IVP (:func:`dloctl.rod.ivp.positions_at`: control points and s = L pose) at 50, 100, 200 and 400
  segments, vs scipy's DOP853 on the same ODE (rtol 1e-10); a linear fit of cost vs segments;
- the deformation Jacobian with 12 columns (bi-arm) and 6 (p0, R0 fixed: single arm), ``fd`` (forward,
  13 / 7 IVPs) and ``analytic``, vs forward differences over the scipy IVP;
- one full control cycle without perception, replicated from :mod:`dloctl.loop.runner` (estimator
  ``fit`` (the default), Jacobian, damped pseudo-inverse and eq. 2, Γ0 step, IVP to the gripper targets,
  eq. 3 twists, supervisor) for 3, 4 and 8 control points, on a loop state taken mid-run from a closed
  loop with the simulated plant; vs the same cycle with every IVP and the Jacobian on the scipy IVP;
  and the cycle's stages one by one (4 control points; with the ``fit`` estimator's model rebuild, which
  a cycle pays when its estimate moved past the refresh); the fold guard's margin and its ascent and
  barrier regimes (3 control points, where the ascent has a null space); and, for the runner's own
  step, what one cycle calls (:func:`count_calls`: IVPs, analytic Jacobians and the fold guard's end
  blocks, model copies; counts do not depend on the machine's load, timings do);
- one simulated-plant step (``sim_rod`` ``command``: warm-started clamped–clamped solve of the true
  object), vs a scipy LM shooting solve (``least_squares``) of the same move from the same warm start;
- first-call compile cost (a fresh process with an empty NUMBA_CACHE_DIR vs the same, warm) and the
  process start to first cycle of ``dloctl run`` (time until the first trace line exists), vs the bare
  interpreter importing the third-party stack.

Goals (this machine, one core, 100 segments, 4 control points, bi-arm): cycle <= 250 us median and
>= 300x the scipy-FD cycle; IVP <= 40 us; plant step <= 1 ms; ``dloctl run`` start to first cycle <=
3 s with a warm cache. The table is printed and written to benchmarks/results/loop.json.
"""

from __future__ import annotations

import os
import sys

# One thread per library and one core, fixed before numpy, scipy or numba are imported.
for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import argparse  # noqa: E402  # imports below must see the thread settings above
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402
from unittest import mock  # noqa: E402

import dloctl_plugins.estimators.fit as fit_module  # noqa: E402
import numpy as np  # noqa: E402

from dloctl import registry  # noqa: E402
from dloctl.config import RunConfig, build_model, validate_task  # noqa: E402
from dloctl.contracts import EstimatorInput, Frame, JacobianResult, PluginContext, Pose  # noqa: E402
from dloctl.control.fold import FoldGuard, fold_margin  # noqa: E402
from dloctl.control.law import LawStep, pose_twist, shape_step  # noqa: E402
from dloctl.control.safety import Supervisor  # noqa: E402
from dloctl.rod import Gamma0, RodModel, solve_clamped_clamped  # noqa: E402
from dloctl.rod.ivp import PointPlan, plan_points, positions_at  # noqa: E402
from dloctl.rod.so3 import exp_so3, log_so3  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference import ScipyFDJacobian, scipy_clamped_clamped, scipy_positions_at  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results" / "loop.json"
GOAL_CYCLE_US = 250.0
GOAL_CYCLE_RATIO = 300.0
GOAL_IVP_US = 40.0
GOAL_PLANT_US = 1000.0
GOAL_START_S = 3.0
SEGMENTS = (50, 100, 200, 400)
CYCLE_POINTS = (3, 4, 8)
# Closed-loop cycles before the state is frozen (0.1 s of the run: past the shooting initial estimate,
# with the Jacobian and the estimator warm). Much longer runs of the 8-point sheathed cable twist the far
# gripper at its angular speed limit until the simulated plant snaps; that is a loop behaviour to fix,
# not something a timing benchmark should depend on.
WARMUP_CYCLES = 10


# ---------------------------------------------------------------------------------------------- timing
def measure(fn: Callable[[], Any], reps: int, warmup: int = 3) -> dict[str, float]:
    """Median and spread (10th, 90th percentile) of ``reps`` calls [us]."""
    for _ in range(warmup):
        fn()
    t = np.empty(reps)
    clock = time.perf_counter_ns
    for i in range(reps):
        a = clock()
        fn()
        t[i] = clock() - a
    t *= 1e-3
    return {"median_us": float(np.median(t)), "p10_us": float(np.percentile(t, 10)),
            "p90_us": float(np.percentile(t, 90)), "reps": reps}


# What one cycle calls, counted (deterministic, unlike timings on a shared machine): compiled IVPs
# (positions_at's kernel and the shooting solver's end-only one), analytic Jacobians (whole, and the
# fold guard's end blocks without control points) and model copies (RodModel._derived: the estimator's
# rebuilds and the scaled copies behind them).
COUNTED = (
    ("ivp", "dloctl.rod.kernels", "integrate_points"),
    ("ivp_end", "dloctl.rod.kernels", "integrate_end"),
    ("jacobian", "dloctl.control.analytic", "variational_jacobian"),
    ("jacobian_with_columns", "dloctl.control.analytic", "jacobian_and_sensitivities"),  # the Jacobian carrying the fit's directions
    ("columns", "dloctl.estimation.stiffness", "parameter_sensitivities"),  # the fit's own pass for its columns
    ("jacobian_end_block", "dloctl.control.analytic", "end_block_margins"),  # the fold guard's batches of end blocks (other paths)
    ("guard_end_pass", "dloctl.control.analytic", "fold_gradient"),  # the fold guard's gradient: one end pass
    ("model_copy", "dloctl.rod.model", "RodModel._derived"),
)


def count_calls(fn: Callable[[], Any], reps: int) -> dict[str, float]:
    """Calls per ``fn()`` of each :data:`COUNTED` function over ``reps`` calls; ``jacobian`` counts
    whole Jacobians (``jacobian_with_columns`` those carrying the fit's directions, ``columns`` the fit's
    own passes), ``jacobian_end_block`` the fold guard's end blocks for differences of h (no control points),
    ``guard_end_pass`` its exact gradient's one end pass."""
    import importlib

    counts = dict.fromkeys([k for k, _, _ in COUNTED], 0)
    patches = []
    for key, module, name in COUNTED:
        owner: Any = importlib.import_module(module)
        attr = name
        if "." in name:
            cls, attr = name.split(".")
            owner = getattr(owner, cls)
        original = getattr(owner, attr)

        def counted(*args: Any, _key: str = key, _orig: Any = original, **kw: Any) -> Any:
            # a batch of end blocks counts each of its initial values (R0s (k, 3, 3))
            counts[_key] += args[1].shape[0] if _key == "jacobian_end_block" else 1
            return _orig(*args, **kw)

        patches.append(mock.patch.object(owner, attr, counted))
    for ptc in patches:
        ptc.start()
    try:
        for _ in range(reps):
            fn()
    finally:
        for ptc in patches:
            ptc.stop()
    return {k: v / reps for k, v in counts.items()}


@dataclass
class Row:
    group: str
    obj: str
    case: str
    figure: dict[str, float]
    reference: str = ""
    ref: dict[str, float] | None = None
    goals: list[tuple[str, bool]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        return self.ref["median_us"] / self.figure["median_us"] if self.ref else math.nan

    def as_dict(self) -> dict[str, Any]:
        return {"group": self.group, "object": self.obj, "case": self.case, **self.figure,
                "reference": self.reference, "ref_median_us": self.ref["median_us"] if self.ref else None,
                "ref_reps": self.ref["reps"] if self.ref else None, "ratio": self.ratio,
                "goals": [{"goal": g, "pass": ok} for g, ok in self.goals], **self.extra}


def _fmt(us: float) -> str:
    if not math.isfinite(us):
        return "-"
    if us >= 1e6:
        return f"{us / 1e6:.2f} s"
    if us >= 1e3:
        return f"{us / 1e3:.2f} ms"
    return f"{us:.1f} us"


def print_table(rows: list[Row]) -> None:
    head = (f"{'group':<9} {'object':<15} {'case':<34} {'median':>10} {'IVPs':>7} {'[p10, p90]':>21} {'reference':<26} "
            f"{'ref':>10} {'ref/fig':>8}  goals")
    print(head)
    print("-" * len(head))
    for r in rows:
        f = r.figure
        spread = f"[{_fmt(f['p10_us'])}, {_fmt(f['p90_us'])}]"
        ratio = "-" if not math.isfinite(r.ratio) else (
            f"{r.ratio:.0f}x" if r.ratio >= 100 else f"{r.ratio:.1f}x" if r.ratio >= 1 else f"{r.ratio:.3f}x")
        goals = "  ".join(f"{'PASS' if ok else 'MISS'} {g}" for g, ok in r.goals)
        ref = _fmt(r.ref["median_us"]) if r.ref else "-"
        ivps = r.extra.get("ivps", math.nan)
        ivps_txt = f"{ivps:.1f}" if math.isfinite(ivps) and ivps < 1e4 else f"{ivps:.3g}" if math.isfinite(ivps) else "-"
        print(f"{r.group:<9} {r.obj:<15} {r.case:<34} {_fmt(f['median_us']):>10} {ivps_txt:>7} {spread:>21} {r.reference:<26} "
              f"{ref:>10} {ratio:>8}  {goals}")


# ---------------------------------------------------------------------------------------------- configs
def compose_run(*overrides: str) -> RunConfig:
    """The run config exactly as ``dloctl run`` composes it (Hydra, structured schemas)."""
    from dloctl.cli import rewrite_overrides
    from dloctl.config import compose_config

    return compose_config(rewrite_overrides(["ui=none", *overrides]))[1]


def default_objects() -> list[str]:
    from dloctl.cli import group_options

    return [o for o in group_options("object") if not o.startswith("_")]


# ---------------------------------------------------------------------------------------------- the cycle
@dataclass
class LoopState:
    """What one cycle of the runner reads: the frame, grippers and the previous cycle's results."""

    frame: Frame
    grippers: list[Pose]
    target: np.ndarray
    gamma_hat: Gamma0 | None = None
    gamma_next: Gamma0 | None = None
    jac: JacobianResult | None = None
    gain_pinv: np.ndarray | None = None


@dataclass
class Scene:
    name: str
    rc: RunConfig
    model: RodModel
    plan: PointPlan
    ctx: PluginContext
    robot: Any
    estimator: Any
    jacobian: Any
    sup: Supervisor
    state: LoopState


PositionsFn = Callable[[RodModel, Gamma0, PointPlan], tuple[np.ndarray, np.ndarray, np.ndarray]]


def control_cycle(
    sc: Scene, st: LoopState, estimator: Any, jacobian: Any, positions: PositionsFn = positions_at
) -> tuple[LoopState, np.ndarray]:
    """One updating cycle of :meth:`dloctl.loop.runner.Trial._run` after the perception read: estimator,
    Jacobian, eq. (2), the fold margin, Γ0 step, IVP to the targets, relative end-pose targets, eq. (3),
    supervisor (the fold guard's zones are measured apart, :func:`bench_guard`)."""
    c = sc.rc.controller
    model, plan = sc.model, sc.plan
    eps = (st.target - st.frame.markers).reshape(-1)
    data = EstimatorInput(st.frame, eps, st.grippers, st.gamma_hat, st.gamma_next,
                          None if st.gain_pinv is None else st.gain_pinv @ eps, jacobian=st.jac)
    gamma_hat = estimator.initialize(data) if st.gamma_hat is None else estimator.update(data)
    jac = jacobian.compute(model, gamma_hat, plan)
    law = shape_step(jac, eps, c.gain, c.damping)
    fold_margin(jac, model.length)  # the runner's every-cycle fold margin (the guard's zones apart)
    gamma_next = gamma_hat.perturbed(law.step)
    _, pe, Re = positions(model, gamma_next, plan)
    targets = relative_targets(st.grippers, gamma_hat, jac.end_pose, gamma_next, Pose(pe, Re))
    raw = np.array([pose_twist(g, t, c.translation_gain, c.rotation_gain, math.inf, math.inf)
                    for g, t in zip(st.grippers, targets, strict=True)])
    verdict = sup_filter(sc, raw, st.grippers)
    (jac.J @ law.step).reshape(-1, 3)  # the runner's predicted marker motion (cosine metric)
    return LoopState(st.frame, st.grippers, st.target, gamma_hat, gamma_next, jac, law.gain_pinv), verdict


def relative_targets(
    grippers: list[Pose], gamma_hat: Gamma0, end_now: Pose, gamma_next: Gamma0, end_next: Pose
) -> list[Pose]:
    """The runner's gripper targets: the model's end-pose increments applied to the measured grippers."""
    model_now = [Pose(gamma_hat.p0, gamma_hat.R0), end_now]
    model_next = [Pose(gamma_next.p0, gamma_next.R0), end_next]
    return [Pose(g.p + (b.p - a.p), exp_so3(log_so3(b.R @ a.R.T)) @ g.R)
            for g, a, b in zip(grippers, model_now, model_next, strict=True)]


def sup_filter(sc: Scene, raw: np.ndarray, grippers: list[Pose]) -> np.ndarray:
    return sc.sup.filter(raw, grippers, sc.rc.controller.dt_s).twists


def _interp(a: Pose, b: Pose, t: float) -> Pose:
    return Pose(a.p + t * (b.p - a.p), exp_so3(t * log_so3(b.R @ a.R.T)) @ a.R)


def build_scene(name: str, n_points: int, warmup_cycles: int, seed: int = 0) -> Scene:
    """Object ``name`` held by two simulated arms, ``n_points`` evenly spaced control points, a target
    the arms can carry the object to, and a loop state after ``warmup_cycles`` closed-loop cycles."""
    rc = compose_run(f"object={name}", "task=biarm", "estimator=fit", "jacobian=analytic", "robot=sim_rod")
    L = rc.object.length
    rc.object.markers = [L * (i + 1) / (n_points + 1) for i in range(n_points)]
    marker_s = validate_task(rc.object, rc.task)
    model = build_model(rc.object)
    plan = plan_points(model, marker_s)
    ctx = PluginContext(model=model, marker_s=marker_s, arms=2, rng=np.random.default_rng(seed),
                        dt_s=rc.controller.dt_s)
    robot = registry.build("robot", rc.robot.name, rc.robot.params, ctx)
    ctx.world = robot.world
    R = exp_so3(np.array([0.0, math.pi / 2, 0.0]))  # local z (the rod's tangent) along world +x
    init = [Pose(np.zeros(3), R), Pose(np.array([0.7 * L, 0.0, 0.0]), R)]
    goal = [Pose(L * np.array([0.02, -0.03, 0.02]), exp_so3(np.array([0.0, 0.0, -0.2])) @ R),
            Pose(L * np.array([0.64, 0.12, 0.06]), exp_so3(np.array([0.3, 0.0, 0.25])) @ R)]
    robot.place(init)
    for t in np.linspace(0.0, 1.0, 21)[1:]:  # carry the object to the goal poses: an attainable target
        robot.world.settle(_interp(init[0], goal[0], t), _interp(init[1], goal[1], t))
    target = robot.world.markers()
    robot.place(init)
    estimator = registry.build("estimator", rc.estimator.name, rc.estimator.params, ctx)
    jacobian = registry.build("jacobian", rc.jacobian.name, rc.jacobian.params, ctx)
    sup = Supervisor(rc.controller.safety, L, 2, None)
    frame = Frame(0.0, robot.world.markers(), 1)
    sc = Scene(name, rc, model, plan, ctx, robot, estimator, jacobian, sup, LoopState(frame, robot.grippers(), target))
    st = sc.state
    for k in range(warmup_cycles):  # the closed loop, as the runner runs it, to get a mid-run state
        st, twists = control_cycle(sc, st, estimator, jacobian)
        robot.command(twists, rc.controller.dt_s)
        st.frame = Frame((k + 1) * rc.controller.dt_s, robot.world.markers(), k + 2)
        st.grippers = robot.grippers()
    sc.state = st
    return sc


# ---------------------------------------------------------------------------------------------- sections
def bench_ivp(sc: Scene, reps: int, ref_reps: int) -> list[Row]:
    g = sc.state.gamma_hat
    assert g is not None
    ref = measure(lambda: scipy_positions_at(sc.model, g, sc.plan), ref_reps, warmup=1)
    rows, med = [], []
    for n in SEGMENTS:
        model = sc.model.with_options(n_segments=n)
        plan = plan_points(model, sc.ctx.marker_s)
        fig = measure(partial(positions_at, model, g, plan), reps)
        med.append(fig["median_us"])
        goals = [(f"IVP <= {GOAL_IVP_US:.0f} us", fig["median_us"] <= GOAL_IVP_US)] if n == 100 else []
        rows.append(Row("ivp", sc.name, f"{n} segments, 4 points + end", fig, "scipy DOP853 rtol 1e-10", ref, goals))
    slope, intercept = np.polyfit(np.array(SEGMENTS, dtype=float), np.array(med), 1)
    for r in rows:
        r.extra["fit"] = {"slope_us_per_segment": float(slope), "intercept_us": float(intercept)}
    print(f"  ivp cost fit, {sc.name}: {intercept:.2f} us + {slope * 1e3:.1f} ns x segments")
    return rows


def bench_jacobian(sc: Scene, reps: int, ref_reps: int) -> list[Row]:
    g = sc.state.gamma_hat
    assert g is not None
    rows = []
    for label, fixed in (("12 columns", []), ("6 columns (p0, R0 fixed)", ["p0", "R0"])):
        mask = np.ones(12, dtype=bool)
        mask[: 6 if fixed else 0] = False
        ref = measure(partial(ScipyFDJacobian(mask).compute, sc.model, g, sc.plan), ref_reps, warmup=1)
        for name, params in (("fd", {"scheme": "forward", "fixed": fixed}), ("analytic", {"fixed": fixed})):
            plugin = registry.build("jacobian", name, params, sc.ctx)
            fig = measure(partial(plugin.compute, sc.model, g, sc.plan), reps)
            rows.append(Row("jacobian", sc.name, f"{name}, {label}", fig, "FD over scipy IVP", ref))
    return rows


def bench_cycle(sc: Scene, reps: int, ref_reps: int, stages: bool) -> list[Row]:
    st = sc.state
    nc = sc.plan.idx.shape[0]
    fig = measure(lambda: control_cycle(sc, st, sc.estimator, sc.jacobian), reps)
    fd = registry.build("jacobian", "fd", {"scheme": "forward"}, sc.ctx)
    fig_fd = measure(lambda: control_cycle(sc, st, sc.estimator, fd), reps)
    ref_est = registry.build("estimator", "fit", sc.rc.estimator.params, sc.ctx)
    ref_jac = ScipyFDJacobian(np.ones(12, dtype=bool))
    # the same code with every IVP on scipy: the estimator's own IVPs included
    with mock.patch.object(fit_module, "positions_at", scipy_positions_at):
        ref = measure(lambda: control_cycle(sc, st, ref_est, ref_jac, scipy_positions_at), ref_reps, warmup=1)
    real = real_step(sc)
    fig_real = measure(real, reps)
    calls = count_calls(real, max(reps // 4, 20))
    goals, ratio_goal = [], []
    if nc == 4 and sc.model.grid.n == 100:
        goals = [(f"cycle <= {GOAL_CYCLE_US:.0f} us", fig_real["median_us"] <= GOAL_CYCLE_US)]
        ratio_goal = [(f"ratio >= {GOAL_CYCLE_RATIO:.0f}x", ref["median_us"] / fig["median_us"] >= GOAL_CYCLE_RATIO)]
    rows = [Row("cycle", sc.name, f"{nc} points, the runner's shape step + supervisor", fig_real,
                "same cycle, scipy IVP + FD", ref, goals, {"calls_per_cycle": calls}),
            Row("cycle", sc.name, f"{nc} points, analytic (replica on swappable IVPs)", fig, "same cycle, scipy IVP + FD", ref,
                ratio_goal, {"fit_misfit_m": sc.estimator.last_misfit_m}),
            Row("cycle", sc.name, f"{nc} points, fd forward (replica)", fig_fd, "same cycle, scipy IVP + FD", ref)]
    if stages:
        rows += bench_stages(sc, reps)
    return rows


def real_step(sc: Scene, warmup_cycles: int = 150) -> Callable[[], Any]:
    """The runner's own updating cycle after the perception read — :meth:`Trial.shape_step` (estimate,
    Jacobian, eq. 2, fold guard, trust region, targets) then eq. (3) and the supervisor, as
    :meth:`Trial._run` calls them — on the mid-run state of a real trial of the scene (same object,
    control points and target; ``warmup_cycles`` cycles run first)."""
    import copy

    from dloctl.loop.runner import build_trial

    rc = copy.deepcopy(sc.rc)
    L = rc.object.length
    rc.task.target, rc.task.target_points = "points", sc.state.target.tolist()
    rc.task.initial = "poses"
    rc.task.initial_poses = [[0.0, 0.0, 0.0, 0.0, math.pi / 2, 0.0], [0.7 * L, 0.0, 0.0, 0.0, math.pi / 2, 0.0]]
    rc.task.max_iterations = warmup_cycles
    trial = build_trial(rc, [])
    trial.run()  # to a mid-run state; the trial's own loop state stays in trial._state
    st, c = trial._state, rc.controller
    frame = trial.plugins.perception.read(st.clock.now)
    grippers = trial.plugins.robot.grippers()
    sup = Supervisor(c.safety, L, 2, None)

    def step() -> Any:
        timing: dict[str, float] = {}
        trial.shape_step(st, frame, grippers, c.gain, timing, time.perf_counter())
        raw = np.array([pose_twist(g, t, c.translation_gain, c.rotation_gain, math.inf, math.inf)
                        for g, t in zip(grippers, st.targets_out, strict=True)])
        return sup.filter(raw, grippers, c.dt_s)

    return step


def _ivp_probe(sc: Scene) -> Callable[[], int]:
    """One IVP of the ``ivp`` rows' kind (the scene's model on 100 segments, 4 points + the end, at the
    scene's state), timed [ns]: called once per closed-loop cycle, beside the cycle it is the unit of
    (the host's speed drifts within one run by more than the changes these rows measure). The third of
    three in a row is timed: the first after a cycle runs on cold caches (~10 % slower), the ``ivp``
    rows' repetitions on warm ones."""
    g = sc.state.gamma_hat
    assert g is not None
    return ivp_timer(sc.model, g)


def ivp_timer(model: RodModel, g: Gamma0) -> Callable[[], int]:
    """:func:`_ivp_probe`'s timer for ``model`` (re-gridded to 100 segments, 4 points + the end) at ``g``."""
    model = model.with_options(n_segments=100)
    plan = plan_points(model, np.array([model.length * (i + 1) / 5 for i in range(4)]))
    clock = time.perf_counter_ns

    def probe() -> int:
        positions_at(model, g, plan)
        positions_at(model, g, plan)
        a = clock()
        positions_at(model, g, plan)
        return clock() - a

    return probe


def _with_interleaved_ivp(fig: dict[str, Any], ivp_ns: list[int]) -> dict[str, Any]:
    """``fig`` with the median of the IVPs timed beside its calls (``ivp_interleaved_us``)."""
    return {**fig, "ivp_interleaved_us": float(np.median(np.array(ivp_ns, dtype=float))) * 1e-3}


def _figures(ns: list[int]) -> dict[str, Any]:
    """:func:`measure`'s figures [us] of per-call times ``ns`` [ns]."""
    t = np.array(ns, dtype=float) * 1e-3
    return {"median_us": float(np.median(t)), "p10_us": float(np.percentile(t, 10)),
            "p90_us": float(np.percentile(t, 90)), "reps": int(t.size)}


def _closed_loop_trial(sc: Scene, jacobian: str, iterations: int, *overrides: str) -> Any:
    """A closed-loop trial of the scene (its object, control points and target; the simulated plant; the
    default estimator, ``jacobian`` and ``overrides``) that runs exactly ``iterations`` cycles."""
    import copy

    from dloctl.loop.runner import build_trial

    rc = compose_run(f"object={sc.name}", "task=biarm", "estimator=fit", f"jacobian={jacobian}", "robot=sim_rod", *overrides)
    rc.object.markers = copy.deepcopy(sc.rc.object.markers)
    L = rc.object.length
    rc.task.target, rc.task.target_points = "points", sc.state.target.tolist()
    rc.task.initial = "poses"
    rc.task.initial_poses = [[0.0, 0.0, 0.0, 0.0, math.pi / 2, 0.0], [0.7 * L, 0.0, 0.0, 0.0, math.pi / 2, 0.0]]
    rc.task.max_iterations = iterations
    rc.task.tolerance_mm = 1e-6  # out of reach, and no stall or timeout stop: the trial runs every cycle asked for
    rc.task.stall_s = rc.task.timeout_s = 3600.0
    return build_trial(rc, [])


def closed_loop_stages(sc: Scene, cycles: int, warmup_cycles: int = 50) -> list[Row]:
    """The default cycle's stages timed call by call inside a closed-loop trial of the scene (as
    :func:`closed_loop_step`, defaults): the estimator's update (with the columns the Jacobian's pass
    carried), the Jacobian (its pass with the estimator's directions), the fold guard, the supervisor.
    Each is one wrapper around the plugin's own method (~0.2 us each), so this is a separate trial from
    the ``closed`` rows; calls before ``warmup_cycles`` are dropped."""
    trial = _closed_loop_trial(sc, "analytic", warmup_cycles + cycles)
    clock = time.perf_counter_ns
    calls: dict[str, list[int]] = {}
    cycling = [False]  # the approach's supervisor calls come before the first shape step: not a cycle's
    originals = [(FoldGuard, "apply", FoldGuard.apply), (Supervisor, "filter", Supervisor.filter)]

    def wrap(obj: Any, name: str, label: str) -> None:
        fn = getattr(obj, name)
        calls[label] = []

        def timed(*args: Any, **kw: Any) -> Any:
            a = clock()
            out = fn(*args, **kw)
            if cycling[0]:
                calls[label].append(clock() - a)
            return out

        setattr(obj, name, timed)

    step = trial.shape_step
    probe, ivp_ns = _ivp_probe(sc), []

    def first(*args: Any, **kw: Any) -> Any:
        cycling[0] = True
        ivp_ns.append(probe())
        return step(*args, **kw)

    trial.shape_step = first  # type: ignore[method-assign]  # instance attribute shadows the method
    wrap(trial.plugins.estimator, "update", "estimator.update (fit, the columns from the Jacobian's pass)")
    wrap(trial.plugins.jacobian, "compute_with", "jacobian.compute_with (analytic + the fit's directions)")
    wrap(FoldGuard, "apply", "fold guard (its margin every cycle, its end pass in its zones)")
    wrap(Supervisor, "filter", "supervisor.filter")
    try:
        trial.run()
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)
    nc = sc.plan.idx.shape[0]
    rows = []
    for label, ns in calls.items():
        if len(ns) > warmup_cycles:
            rows.append(Row("closed", sc.name, f"{nc} points, in closed loop: {label}",
                            _with_interleaved_ivp(_figures(ns[warmup_cycles:]), ivp_ns[warmup_cycles:])))
    return rows


def closed_loop_step(sc: Scene, jacobian: str, cycles: int, warmup_cycles: int = 50, *overrides: str) -> dict[str, Any]:
    """The runner's own step timed cycle by cycle inside a closed-loop trial of the scene (same object,
    control points and target as :func:`real_step`, the simulated plant moving the object between
    cycles): :meth:`Trial.shape_step` plus the :meth:`Supervisor.filter` call of the same cycle, as
    :meth:`Trial._run` makes them, with ``jacobian`` (``analytic``: the default; ``adaptive``: the model
    Jacobian corrected by the measured response, which learns only from states that move). The first
    ``warmup_cycles`` cycles are dropped; ``overrides``: further run-config overrides (e.g. the fit's
    ``estimator.params.columns=exact``). Figures [us] as :func:`measure` gives them."""
    trial = _closed_loop_trial(sc, jacobian, warmup_cycles + cycles, *overrides)
    per_cycle: list[int] = []  # ns: shape step + the supervisor calls that follow it
    clock = time.perf_counter_ns
    step_fn, filter_fn = trial.shape_step, Supervisor.filter
    probe, ivp_ns = _ivp_probe(sc), []

    def timed_step(*args: Any, **kw: Any) -> Any:
        ivp_ns.append(probe())  # before the step: its supervisor calls follow it
        a = clock()
        out = step_fn(*args, **kw)
        per_cycle.append(clock() - a)
        return out

    def timed_filter(self: Supervisor, *args: Any, **kw: Any) -> Any:
        a = clock()
        out = filter_fn(self, *args, **kw)
        if per_cycle:  # the approach's filter calls before the first cycle are not a cycle's
            per_cycle[-1] += clock() - a
        return out

    trial.shape_step = timed_step  # type: ignore[method-assign]  # instance attribute shadows the method
    with mock.patch.object(Supervisor, "filter", timed_filter):
        trial.run()
    if len(per_cycle) <= warmup_cycles:
        raise RuntimeError(f"closed loop {sc.name}, jacobian={jacobian}: the trial ended before {warmup_cycles} cycles")
    return _with_interleaved_ivp(_figures(per_cycle[warmup_cycles:]), ivp_ns[warmup_cycles:])


def bench_closed_loop(sc: Scene, cycles: int) -> list[Row]:
    """:func:`closed_loop_step` with the defaults (the fit's exact columns; the map from the loop's own
    motion, ``controller.response``, on), with its finite-difference columns (``estimator.params.columns=fd``),
    with ``jacobian=adaptive``, without ``controller.response`` and with it at ``gate=0`` (the learned
    map and its ridge solve in every cycle)."""
    nc = sc.plan.idx.shape[0]
    variants = (("analytic", "analytic", ()), ("analytic, columns=fd", "analytic", ("estimator.params.columns=fd",)),
                ("adaptive", "adaptive", ()),
                ("controller.response off", "analytic", ("controller.response.enabled=false",)),
                ("controller.response gate=0", "analytic", ("controller.response.gate=0",)))
    return [Row("closed", sc.name, f"{nc} points, runner step in closed loop, {label}", closed_loop_step(sc, name, cycles, 50, *extra))
            for label, name, extra in variants] + closed_loop_stages(sc, cycles)


def add_ivp_units(rows: list[Row]) -> None:
    """Every row's median also in IVPs of the same run: / the median of one IVP (100 segments, 4 points +
    the end) of the same object (rows without an object of their own: the first object's IVP)."""
    ivp = {r.obj: r.figure["median_us"] for r in rows if r.group == "ivp" and r.case.startswith("100 segments")}
    first = next(iter(ivp.values()), math.nan)
    for r in rows:
        # rows timed beside IVPs of their own (closed loop): in those; the others in the run's IVP row
        unit = r.figure.get("ivp_interleaved_us") or ivp.get(r.obj, first)
        r.extra["ivp_us"] = unit
        r.extra["ivps"] = r.figure["median_us"] / unit


def _one_step(sc: Scene) -> tuple[np.ndarray, EstimatorInput, Gamma0, JacobianResult, LawStep]:
    """The scene's cycle inputs and one step of it: (ε, estimator input, Γ̂0, Jacobian, eq. 2's step)."""
    st, c = sc.state, sc.rc.controller
    assert st.gamma_hat is not None and st.jac is not None
    eps = (st.target - st.frame.markers).reshape(-1)
    data = EstimatorInput(st.frame, eps, st.grippers, st.gamma_hat, st.gamma_next,
                          None if st.gain_pinv is None else st.gain_pinv @ eps, jacobian=st.jac)
    gh = sc.estimator.update(data)
    jac = sc.jacobian.compute(sc.model, gh, sc.plan)
    return eps, data, gh, jac, shape_step(jac, eps, c.gain, c.damping)


def bench_stages(sc: Scene, reps: int) -> list[Row]:
    """The cycle's stages one by one, on the same state (what the 'where the time goes' text cites)."""
    st, c = sc.state, sc.rc.controller
    eps, data, gh, jac, law = _one_step(sc)
    gn = gh.perturbed(law.step)
    _, pe, Re = positions_at(sc.model, gn, sc.plan)
    tg = [Pose(g.p + 1e-3, g.R) for g in st.grippers]
    def twists() -> np.ndarray:
        return np.array([pose_twist(g, t, c.translation_gain, c.rotation_gain, math.inf, math.inf)
                         for g, t in zip(st.grippers, tg, strict=True)])

    raw = twists()
    est = sc.estimator
    dirs = est.parameter_directions(est.model, gh) if hasattr(est, "parameter_directions") else None
    stages: list[tuple[str, Callable[[], Any]]] = [
        ("estimator.update (fit)", lambda: sc.estimator.update(data)),
        ("jacobian.compute (analytic)", lambda: sc.jacobian.compute(sc.model, gh, sc.plan)),
    ]
    if dirs is not None:  # the runner's Jacobian: the same pass carrying the fit's exact columns' directions
        n = dirs.forcing.shape[0]
        stages.append((f"jacobian.compute_with (analytic + the fit's {n} directions)",
                       lambda: sc.jacobian.compute_with(est.model, gh, sc.plan, dirs)))
    stages += [
        ("shape_step (pinv + eq. 2)", lambda: shape_step(jac, eps, c.gain, c.damping)),
        ("Gamma0.perturbed", lambda: gh.perturbed(law.step)),
        ("positions_at (targets IVP)", lambda: positions_at(sc.model, gn, sc.plan)),
        ("Gamma0(...) construction", lambda: Gamma0(gh.p0, gh.R0, gh.n0, gh.m0)),
        ("relative targets (2 arms)", lambda: relative_targets(st.grippers, gh, jac.end_pose, gn, Pose(pe, Re))),
        ("pose_twist x 2", twists),
        ("supervisor.filter", lambda: sc.sup.filter(raw, st.grippers, c.dt_s)),
        (f"fit model rebuild ({_rebuilt(sc.estimator)} models + grids)", model_rebuild(sc.estimator)),
    ]
    return [Row("stage", sc.name, name, measure(fn, reps)) for name, fn in stages]


def _rebuilt(estimator: Any) -> int:
    """How many models a refresh of the ``fit`` estimator builds: the model in use, with finite-difference
    columns its θ + h copy, and one per finite-difference column."""
    a = estimator.adapted
    return 1 + (not a.exact) + len(a.column_models)


def model_rebuild(estimator: Any) -> Callable[[], None]:
    """One rebuild of the ``fit`` estimator's models on a copy of its adapted model (the estimator's own
    state is left alone): the model at θ, at θ + h and each profile column's, then their integration
    grids (built on first use, in the next IVP), as a cycle whose estimate moved past the refresh pays."""
    import copy

    adapted = copy.deepcopy(estimator.adapted)
    theta = [adapted.log_stiffness]

    def rebuild() -> None:
        theta[0] += 1e-4  # a new θ each time: no cache can hide the work
        adapted.set(theta[0], force=True)
        for m in (adapted.model, *([] if adapted.exact else [adapted.model_h]), *adapted.column_models):
            _ = m.grid

    return rebuild


def bench_guard(sc: Scene, reps: int) -> list[Row]:
    """The fold guard (added to the runner's cycle in sessions 2-3, not in :func:`control_cycle`): its
    margin every cycle, and its two regimes forced on this state by zones above any margin. Run on the
    3-point scene: with 3 markers and two arms the marker Jacobian has the null space the ascent uses."""
    from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian

    c = sc.rc.controller
    _, _, gh, jac, law = _one_step(sc)
    mask = jac.mask

    def guard(zone: float, ascent_zone: float) -> FoldGuard:
        return FoldGuard(zone, 0.0, c.fold_rate, mask, AnalyticJacobian(AnalyticConfig()), damping=c.damping, ascent_zone=ascent_zone,
                         ascent_rate=c.fold_ascent_rate, ascent_cap=c.fold_ascent_cap)

    ascent, barrier = guard(0.0, 10.0), guard(10.0, 10.0)
    assert ascent.apply(law.step, jac, sc.model, gh, sc.plan).margin < 10.0  # the zones really contain h
    stages: list[tuple[str, Callable[[], Any]]] = [
        ("fold margin (6x6 SVD, every cycle)", lambda: fold_margin(jac, sc.model.length)),
        ("fold guard: ascent zone (one end pass)", lambda: ascent.apply(law.step, jac, sc.model, gh, sc.plan)),
        ("fold guard: barrier zone (one end pass)", lambda: barrier.apply(law.step, jac, sc.model, gh, sc.plan)),
    ]
    return [Row("stage", sc.name, f"{name}, {sc.plan.idx.shape[0]} points", measure(fn, reps)) for name, fn in stages]


def bench_plant(sc: Scene, reps: int, ref_reps: int) -> list[Row]:
    robot, dt = sc.robot, sc.rc.controller.dt_s
    speed, radius = 0.05, 0.01  # the far gripper runs a 1 cm circle at 5 cm/s (loop-like motions)
    w = speed / radius
    k = [0]

    def step() -> None:
        t = k[0] * dt
        twists = np.zeros((2, 6))
        twists[1, :3] = speed * np.array([-math.sin(w * t), math.cos(w * t), 0.0])
        twists[1, 3:] = 0.2 * np.array([math.cos(w * t), 0.0, math.sin(w * t)])
        robot.command(twists, dt)
        k[0] += 1

    fig = measure(step, reps, warmup=5)
    world = robot.world
    start, end = world.end_poses(robot.grippers())
    moves = [Pose(end.p + 1e-3 * np.array([math.cos(a), math.sin(a), 0.0]), exp_so3(np.array([0.0, 0.0, 2e-3])) @ end.R)
             for a in np.linspace(0.0, 2 * math.pi, ref_reps + 1)]
    guess = world.shape.gamma0
    it = iter(moves * 2)
    ref = measure(lambda: scipy_clamped_clamped(world.model, start, next(it), guess), ref_reps, warmup=1)
    it2 = iter(moves * (reps // len(moves) + 2))

    def warm_solve() -> None:
        e = next(it2)
        solve_clamped_clamped(world.model, (start.p, start.R), (e.p, e.R), guess=guess, check_stability=False)

    solve = measure(warm_solve, reps)
    return [Row("plant", sc.name, "sim_rod command (warm solve)", fig, "scipy LM shooting, warm", ref,
                [(f"plant <= {GOAL_PLANT_US / 1e3:.0f} ms", fig["median_us"] <= GOAL_PLANT_US)]),
            Row("plant", sc.name, "solve_clamped_clamped, warm", solve, "scipy LM shooting, warm", ref)]


# ---------------------------------------------------------------------------------------------- processes
_FIRST_CALLS = r"""
import json, time
t0 = time.perf_counter()
import numpy as np
from dloctl.rod import RodModel, Gamma0, solve_clamped_clamped
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.control.analytic import AnalyticJacobian, AnalyticConfig
from dloctl.control.jacobians import FDJacobian, FDConfig
from dloctl.control.law import shape_step
from dloctl.rod.so3 import exp_so3
t = {"import": time.perf_counter() - t0}
m = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
plan = plan_points(m, np.array([0.16, 0.32, 0.48, 0.64]))
R = exp_so3(np.array([0.0, 1.5707963267948966, 0.0]))
g = Gamma0(np.zeros(3), R, np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.01, 0.0]))
def first(name, fn):
    a = time.perf_counter(); out = fn(); t[name] = time.perf_counter() - a; return out
first("positions_at", lambda: positions_at(m, g, plan))
jac = first("analytic", lambda: AnalyticJacobian(AnalyticConfig()).compute(m, g, plan))
first("fd", lambda: FDJacobian(FDConfig()).compute(m, g, plan))
first("shape_step", lambda: shape_step(jac, np.zeros(12), 0.1, 1e-3))
first("solve", lambda: solve_clamped_clamped(m, (np.zeros(3), R), (np.array([0.6, 0, 0]), R)))
t["total"] = time.perf_counter() - t0
print(json.dumps(t))
"""


def _first_calls(cache_dir: str) -> dict[str, float]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", _FIRST_CALLS], env=env, capture_output=True, text=True, check=True,
                         cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_compile() -> list[Row]:
    with tempfile.TemporaryDirectory(prefix="dloctl-numba-") as cache:
        cold = _first_calls(cache)
        warm = [_first_calls(cache) for _ in range(3)]
    w = {k: float(np.median([x[k] for x in warm])) for k in cold}
    rows = []
    for key in ("total", "positions_at", "analytic", "fd", "solve"):
        fig = {"median_us": cold[key] * 1e6, "p10_us": cold[key] * 1e6, "p90_us": cold[key] * 1e6, "reps": 1}
        ref = {"median_us": w[key] * 1e6, "reps": 3}
        rows.append(Row("compile", "-", f"1st call, cold cache: {key}", fig, "same, warm cache", ref))
    return rows


def _dloctl_script() -> str:
    script = shutil.which("dloctl", path=str(Path(sys.executable).parent)) or shutil.which("dloctl")
    if script is None:
        raise SystemExit("the dloctl console script is not installed (pip install -e .)")
    return script


def _start_to_first_cycle(obj: str, run_dir: Path) -> tuple[float, float]:
    """(seconds from process start to the first trace line, total process seconds)."""
    cmd = [_dloctl_script(), "run", f"object={obj}", "task=biarm", "estimator=fit", "jacobian=analytic",
           "ui=none", "task.timeout_s=0.02", f"hydra.run.dir={run_dir}"]
    trace = run_dir / "trace.jsonl"
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
    first = math.nan
    while proc.poll() is None:
        if trace.exists() and trace.read_bytes().find(b"\n") >= 0:
            first = time.perf_counter() - t0
            break
        time.sleep(0.002)
    _, err = proc.communicate(timeout=300)
    total = time.perf_counter() - t0
    if math.isnan(first) and trace.exists() and trace.read_bytes().find(b"\n") >= 0:
        first = total  # finished between two polls
    if math.isnan(first):
        raise RuntimeError(f"dloctl run wrote no trace line: {err.decode()[-500:]}")
    return first, total


def bench_start(objects: list[str], reps: int) -> list[Row]:
    floor_cmd = [sys.executable, "-c", "import numpy, scipy.integrate, scipy.optimize, numba, hydra, omegaconf, pandas"]
    floor = []
    for _ in range(reps):
        t0 = time.perf_counter()
        subprocess.run(floor_cmd, check=True, cwd=ROOT)
        floor.append(time.perf_counter() - t0)
    ref = {"median_us": float(np.median(floor)) * 1e6, "reps": reps}
    rows = []
    with tempfile.TemporaryDirectory(prefix="dloctl-start-") as tmp:
        for obj in objects:
            _start_to_first_cycle(obj, Path(tmp) / f"{obj}_prime")  # warm the numba cache for this run
            runs = [_start_to_first_cycle(obj, Path(tmp) / f"{obj}_{i}") for i in range(reps)]
            firsts, totals = [r[0] for r in runs], [r[1] for r in runs]
            fig = {"median_us": float(np.median(firsts)) * 1e6, "p10_us": float(np.min(firsts)) * 1e6,
                   "p90_us": float(np.max(firsts)) * 1e6, "reps": reps}
            ok = fig["median_us"] <= GOAL_START_S * 1e6
            rows.append(Row("start", obj, "dloctl run: start to 1st cycle", fig, "python + 3rd-party imports", ref,
                            [(f"start <= {GOAL_START_S:.0f} s", ok)], {"process_total_s": float(np.median(totals))}))
    return rows


# ---------------------------------------------------------------------------------------------- main
def _machine() -> dict[str, Any]:
    import numba
    import scipy

    cpu = platform.processor()
    info = Path("/proc/cpuinfo")
    if info.exists():
        names = [ln.split(":", 1)[1].strip() for ln in info.read_text().splitlines() if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT)
    commit = git.stdout.strip()
    return {"cpu": cpu, "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "numba": numba.__version__, "commit": commit, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few repetitions, no subprocess rows (a smoke run)")
    ap.add_argument("--objects", nargs="*", default=None, help="objects to run (default: all in conf/object)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    reps, ref_reps = (200, 2) if args.quick else (3000, 9)
    objects = args.objects or default_objects()
    rows: list[Row] = []
    for name in objects:
        print(f"{name}: setting up (closed loop with the simulated plant)...", flush=True)
        scenes = {nc: build_scene(name, nc, warmup_cycles=WARMUP_CYCLES) for nc in CYCLE_POINTS}
        rows += bench_ivp(scenes[4], reps, ref_reps * 3)
        rows += bench_jacobian(scenes[4], reps, ref_reps)
        for nc in CYCLE_POINTS:
            rows += bench_cycle(scenes[nc], reps, ref_reps, stages=nc == 4)
        rows += bench_closed_loop(scenes[4], max(reps // 10, 200))
        rows += bench_closed_loop(scenes[8], max(reps // 10, 200))
        rows += bench_guard(scenes[3], max(reps // 10, 50))
        rows += bench_plant(scenes[4], max(reps // 10, 50), ref_reps)
    if not args.quick:
        print("subprocesses: compile cost and start to first cycle...", flush=True)
        rows += bench_compile()
        rows += bench_start(objects, 3)
    add_ivp_units(rows)
    print()
    print_table(rows)
    print("\ncalls per cycle (the runner's shape step + supervisor, frozen state):")
    for r in rows:
        if "calls_per_cycle" in r.extra:
            print(f"  {r.obj} {r.case[:9]}: " + ", ".join(f"{k} {v:.2f}" for k, v in r.extra["calls_per_cycle"].items()))
    if hasattr(os, "getloadavg"):  # other processes on the same core show up as the p90 tail
        print(f"\nload average during the run: {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    goals = {"cycle_us": GOAL_CYCLE_US, "cycle_ratio": GOAL_CYCLE_RATIO, "ivp_us": GOAL_IVP_US,
             "plant_us": GOAL_PLANT_US, "start_s": GOAL_START_S}
    doc = {"machine": _machine(), "quick": args.quick, "goals": goals, "rows": [r.as_dict() for r in rows]}
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"\nwritten {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out}")
    misses = sum(1 for r in rows for _, ok in r.goals if not ok)
    print(f"{misses} goal(s) missed" if misses else "all goals met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
