"""The closed loop (paper Algorithm 1), assembled from plugins.

perception → estimator → jacobian → law → IVP → supervisor → robot, once per period ``dt_s``; every
cycle emits an :class:`IterationRecord` to the sinks. Simulated time advances by ``dt_s`` per cycle
when the robot simulates (``robot.world``), else wall-clock time is used.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from dloctl import registry
from dloctl.config import RunConfig, build_model, validate_controller, validate_task
from dloctl.contracts import EstimatorInput, JacobianResult, PluginContext, Pose
from dloctl.control.fold import FoldGuard, fold_margin
from dloctl.control.law import LawStep, pose_twist, shape_step
from dloctl.control.safety import Supervisor
from dloctl.errors import ConfigError, DloctlError, HardwareError
from dloctl.loop.control import LoopControl
from dloctl.loop.records import STATUS_CONVERGED, IterationRecord, TrialSummary
from dloctl.loop.sinks import RunWriter, Sink
from dloctl.loop.task import attainable_shape, carry, initial_error_mm, pose_from_list, target_poses
from dloctl.rod import Gamma0
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3, log_so3

__all__ = ["Trial", "build_trial"]


def _pose_list(p: Pose) -> list[float]:
    return [*p.p.tolist(), *log_so3(p.R).tolist()]


def _gamma_list(g: Gamma0) -> list[float]:
    return [*g.p0.tolist(), *log_so3(g.R0).tolist(), *g.n0.tolist(), *g.m0.tolist()]


def shape_points(shape: Any, n: int = 41) -> list[list[float]]:
    """``n`` evenly spaced node positions of a rod shape (for setup.json / shapes.json and plots)."""
    idx = np.linspace(0, shape.p.shape[0] - 1, n).round().astype(int)
    return shape.p[idx].tolist()


@dataclass
class Plugins:
    perception: Any
    estimator: Any
    jacobian: Any
    robot: Any


class Trial:
    """One trial: set-up, loop, summary. Build it with :func:`build_trial`."""

    def __init__(self, cfg: RunConfig, sinks: list[Sink], control: LoopControl | None = None) -> None:
        self.cfg = cfg
        self.sinks = sinks
        c = cfg.controller
        self.control = control or LoopControl(c.gain, c.gain_min, c.gain_max, c.gain_step)
        self.model = build_model(cfg.object)
        self.marker_s = validate_task(cfg.object, cfg.task)
        self.plan = plan_points(self.model, self.marker_s)
        self.arms = cfg.task.arms
        self.base = pose_from_list(cfg.task.base_pose, "task.base_pose") if self.arms == 1 else None
        self.rng = np.random.default_rng(cfg.seed)
        self.extra: dict[str, Any] = {}
        c = cfg.controller
        validate_controller(c)
        self._build_plugins()
        mask = getattr(self.plugins.jacobian, "mask", np.ones(12, dtype=bool))
        self.fold_guard = (
            FoldGuard(c.fold_zone, c.fold_floor, c.fold_rate, mask, damping=c.damping, ascent_zone=c.fold_ascent_zone,
                      ascent_rate=c.fold_ascent_rate, ascent_cap=c.fold_ascent_cap)
            if c.fold_zone > 0 or c.fold_ascent_zone > 0 else None
        )

    # ------------------------------------------------------------------ set-up
    def _build_plugins(self) -> None:
        cfg = self.cfg
        ctx = PluginContext(
            model=self.model, marker_s=self.marker_s, arms=self.arms, rng=self.rng, base_pose=self.base,
            dt_s=cfg.controller.dt_s,
        )
        robot = registry.build("robot", cfg.robot.name, cfg.robot.params, ctx)
        ctx.world = getattr(robot, "world", None)
        self.world = ctx.world
        self._setup_task(robot)
        perception = registry.build("perception", cfg.perception.name, cfg.perception.params, ctx)
        estimator = registry.build("estimator", cfg.estimator.name, cfg.estimator.params, ctx)
        jacobian = registry.build("jacobian", cfg.jacobian.name, cfg.jacobian.params, ctx)
        self.plugins = Plugins(perception, estimator, jacobian, robot)
        self.context = ctx

    def _setup_task(self, robot: Any) -> None:
        task = self.cfg.task
        L = self.model.length
        if task.target == "points":
            self.target = np.asarray(task.target_points, dtype=float)
            self.target_shape = None
        if task.initial == "poses":
            init = [pose_from_list(v, f"task.initial_poses[{i}]") for i, v in enumerate(task.initial_poses)]
            if self.world is not None:
                robot.place(init)
                if self.world.shape is not None and self.world.shape.stable is False:
                    raise ConfigError(
                        "task.initial_poses: the simulated object has only an unstable equilibrium between "
                        "these poses (a real one would snap away); move the grippers"
                    )
        elif self.world is not None:
            init, _ = attainable_shape(self.world, self.rng, task, L, self.base)
            robot.place(init)
        elif task.initial == "random":
            raise ConfigError("task.initial=random needs a simulating robot (robot=sim_rod); on hardware use task.initial=poses or start where the arms are")
        self.initial_shape = self.world.shape if self.world is not None else None
        if task.target == "random":
            if self.world is None:
                raise ConfigError("task.target=random needs a simulating robot (robot=sim_rod); on hardware give task.target=points")
            init_pts = self.world.markers()
            init_shape = self.world.shape
            init_poses = robot.grippers()
            found = None
            for _ in range(40):
                # target poses sampled in the workspace; the target shape is what the object takes when
                # the arms carry it there from the initial shape (so it is attainable on this branch)
                poses = target_poses(self.rng, task.workspace, L, init_poses, self.base)
                shape = None if poses is None else carry(self.world, init_poses, init_shape, poses)
                if shape is None:
                    continue
                pts = np.array([shape.at(s).p for s in self.marker_s])
                if initial_error_mm(pts, init_pts) >= task.min_initial_error_mm:
                    found = (pts, shape, poses)
                    break
            if found is None:
                raise ConfigError("no attainable random target found in task.workspace after 40 draws; widen it or lower task.min_initial_error_mm")
            pts, shape, poses = found
            self.target, self.target_shape, self.target_poses = pts, shape, poses

    # ------------------------------------------------------------------ loop
    def _emit(self, method: str, arg: Any) -> None:
        """Call ``method`` on every sink. The run writer's failures end the trial (nothing may be lost
        silently); a display sink that raises is dropped with one line on stderr, the loop goes on."""
        for sink in list(self.sinks):
            if isinstance(sink, RunWriter):
                getattr(sink, method)(arg)
                continue
            try:
                getattr(sink, method)(arg)
            except Exception as err:  # noqa: BLE001  # a broken display must not stop the arms
                print(f"dloctl: warning: display {type(sink).__name__} failed ({err}); detached", file=sys.stderr)
                self.sinks.remove(sink)

    def run(self) -> TrialSummary:
        t_wall0 = time.perf_counter()
        try:
            return self._run(t_wall0)
        except Exception as err:  # a crashed trial still writes why
            summary = TrialSummary(
                status="error", reason=f"{type(err).__name__}: {err}", iterations=getattr(self, "_k", 0),
                final_mean_error_mm=getattr(self, "_last_mean", math.nan), final_max_error_mm=math.nan,
                initial_mean_error_mm=getattr(self, "_init_mean", math.nan), time_to_1mm_s=None,
                duration_s=getattr(self, "_now", 0.0), wall_s=time.perf_counter() - t_wall0,
                object=self.cfg.object.name, task=self.cfg.task.name, seed=self.cfg.seed,
                snaps=getattr(getattr(self, "world", None), "snaps", None),
                traceback="" if isinstance(err, DloctlError) else traceback.format_exc(),
            )
            self._emit("on_end", summary)
            return summary
        finally:
            for p in (self.plugins.perception, self.plugins.robot):
                with contextlib.suppress(Exception):  # closing must not mask the trial's outcome
                    p.close()

    def _end_increments(self, step: np.ndarray, jac: JacobianResult) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per grasped end, the linearised increment (Δp, Δθ) of eq. (2)'s step: ΔΓ0's own p0, θ0 at
        s = 0, J_end ΔΓ0 at s = L (only the latter with one arm)."""
        assert jac.J_end is not None
        d_end = jac.J_end @ step
        return self._grasped([(step[:3], step[3:6]), (d_end[:3], d_end[3:])])

    def _grasped(self, incs: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The (s = 0, s = L) increments of the ends an arm holds: both, or only s = L with one arm."""
        return incs[1:] if self.arms == 1 else incs

    def _limit_step(self, law: LawStep, incs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[LawStep, float]:
        """Scale eq. (2)'s step so no grasped end's linearised increment exceeds the trust region.
        Returns the step and the factor applied (1.0: unchanged)."""
        c = self.cfg.controller
        max_t = c.step_limit * c.safety.max_speed_m_s / c.translation_gain
        max_r = c.step_limit * c.safety.max_angular_speed_rad_s / c.rotation_gain
        factor = 1.0
        for dp, dr in incs:
            factor = min(factor, max_t / max(float(np.linalg.norm(dp)), 1e-300),
                         max_r / max(float(np.linalg.norm(dr)), 1e-300))
        if factor >= 1.0:
            return law, 1.0
        return LawStep(law.step * factor, law.gain_pinv * factor, law.sigmas), factor

    def _run(self, t_wall0: float) -> TrialSummary:
        cfg, task, c = self.cfg, self.cfg.task, self.cfg.controller
        P = self.plugins
        simulated = self.world is not None
        dt = c.dt_s
        sup = Supervisor(c.safety, self.model.length, self.arms, self.base)
        target = self.target
        now = 0.0
        self._now = 0.0
        frame = P.perception.read(now)
        init_markers = frame.markers
        self._init_mean = initial_error_mm(target, init_markers) if frame.complete else math.nan
        info = {
            "object": cfg.object.name, "task": cfg.task.name, "seed": cfg.seed, "arms": self.arms,
            "marker_s": self.marker_s.tolist(), "n_markers": len(self.marker_s), "target": target.tolist(),
            "initial_markers": init_markers.tolist(), "initial_mean_error_mm": self._init_mean,
            "tolerance_mm": task.tolerance_mm, "dt_s": dt, "run_dir": cfg.run_dir,
            "sigma_threshold": c.safety.sigma_min, "max_speed_m_s": c.safety.max_speed_m_s,
            "max_angular_speed_rad_s": c.safety.max_angular_speed_rad_s,
            "gain_bounds": [c.gain_min, c.gain_max], "gain_step": c.gain_step,
            "stale_timeout_s": c.safety.stale_timeout_s, "workspace_min": list(c.safety.workspace_min),
            "workspace_max": list(c.safety.workspace_max),
            "max_separation_m": self.model.length * (1 - c.safety.separation_margin),
            "target_shape": shape_points(self.target_shape) if self.target_shape is not None else None,
            "initial_shape": shape_points(self.initial_shape) if self.initial_shape is not None else None,
            "length": self.model.length,
            "initial_grippers": [_pose_list(g) for g in P.robot.grippers()],
            "target_grippers": [_pose_list(g) for g in getattr(self, "target_poses", [])] or None,
        }
        self._emit("on_start", info)
        gamma_hat: Gamma0 | None = None
        gamma_next: Gamma0 | None = None
        gain_pinv_prev: np.ndarray | None = None
        last_seq, last_new_frame_t = -1, now
        below, k = 0, 0
        time_to_1mm: float | None = None
        best, best_t = math.inf, 0.0
        held_cycles = 0
        cos_pred: deque[np.ndarray] = deque(maxlen=c.cosine_window)
        cos_meas: deque[np.ndarray] = deque(maxlen=c.cosine_window)
        prev_markers: np.ndarray | None = None
        cosines: list[float] = []
        cycle_ms: list[float] = []
        status, reason = "not_converged", ""
        mean = maxe = math.nan
        targets_out: list[Pose] = []
        last_sigma = math.nan
        since_update = 0
        jac_prev = None
        guard_cycles = barrier_cycles = 0
        guard = self.fold_guard
        end_targets = c.end_targets
        pending_event = ""  # a loop event to show in the next record
        while True:
            if k >= task.max_iterations:
                reason = f"iteration limit {task.max_iterations} reached"
                break
            if now > task.timeout_s:
                reason = f"timeout: {task.timeout_s:.1f} s elapsed with mean error {mean:.3f} mm"
                break
            stop_req = self.control.stop_reason
            if stop_req:
                status, reason = "safety_stop", stop_req
                break
            t0 = time.perf_counter()
            frame = P.perception.read(now)
            t1 = time.perf_counter()
            grippers = P.robot.grippers()
            new_frame = frame.seq != last_seq
            if new_frame:
                last_new_frame_t = now
                last_seq = frame.seq
            stale = now - last_new_frame_t
            event = "; ".join(e for e in (self.control.take_events(), pending_event) if e)
            pending_event = ""
            gain = self.control.gain
            hold_reason = ""
            if self.control.paused:
                hold_reason = "paused"
            elif not frame.complete:
                hold_reason = "markers missing or NaN"
            errors = np.linalg.norm(target - frame.markers, axis=1) * 1e3 if frame.complete else np.full(len(target), np.nan)
            if frame.complete:
                mean, maxe = float(errors.mean()), float(errors.max())
            timing = {"perception": (t1 - t0) * 1e3}
            sigma_min = math.nan
            cosine = math.nan
            model_pts = np.full_like(target, np.nan)
            sup_notes, speed_scale = "", 1.0
            fold_h, fold_active, fold_barrier = math.nan, False, False
            gate = c.settle_translation_m > 0 or c.settle_rotation_rad > 0
            settled = not gate or not targets_out or all(
                np.linalg.norm(g.p - t.p) <= c.settle_translation_m
                and np.linalg.norm(log_so3(g.R @ t.R.T)) <= c.settle_rotation_rad
                for g, t in zip(grippers, targets_out, strict=False)
            )
            settled = settled or since_update >= c.settle_max_cycles
            updated = False
            if hold_reason:
                twists = sup.hold()
                P.robot.hold()
                held_cycles += 1
                t4 = time.perf_counter()
            else:
                t2 = t3 = time.perf_counter()
                if settled or gamma_hat is None:
                    updated = True
                    since_update = 0
                    eps = (target - frame.markers).reshape(-1)
                    data = EstimatorInput(frame, eps, grippers, gamma_hat, gamma_next,
                                          None if gain_pinv_prev is None else gain_pinv_prev @ eps,
                                          extra={"jacobian": jac_prev})
                    gamma_hat = P.estimator.initialize(data) if gamma_hat is None else P.estimator.update(data)
                    # an estimator that adapts the model's parameters exposes the adapted copy
                    model = getattr(P.estimator, "model", None) or self.model
                    t2 = time.perf_counter()
                    jac = P.jacobian.compute(model, gamma_hat, self.plan)
                    jac_prev = jac
                    t3 = time.perf_counter()
                    law = shape_step(jac, eps, gain, c.damping)
                    if guard is not None:
                        guarded = guard.apply(law.step, jac, model, gamma_hat, self.plan)
                        fold_h, fold_active, fold_barrier = guarded.margin, guarded.active, guarded.barrier
                        if guarded.active:
                            guard_cycles += 1
                            barrier_cycles += guarded.barrier
                            law = LawStep(guarded.step, law.gain_pinv, law.sigmas)
                    else:
                        fold_h = fold_margin(jac, model.length)
                    incs = self._end_increments(law.step, jac) if jac.J_end is not None else None
                    if c.step_limit > 0 and incs is not None:
                        law, factor = self._limit_step(law, incs)
                        if factor != 1.0:
                            incs = self._end_increments(law.step, jac)
                    gamma_next = gamma_hat.perturbed(law.step)
                    # Targets are the model's end-pose increments from Γ̂0 to Γ0,k+1 applied to the
                    # measured grippers: when Γ̂0 sits exactly at the grippers (kinematic estimator)
                    # this is the paper's absolute target; when the estimate follows the shape
                    # (fit), a model-vs-reality offset of the ends never moves the arms.
                    if end_targets != "tangent" or incs is None:
                        # the paper's: integrate Γ0,k+1 and take the chord to its end poses (with
                        # "tangent", the linearised increments above: the two ends move in exactly the
                        # ratio the Jacobian assumed, see ControllerConfig.end_targets)
                        _, pe, Re = positions_at(model, gamma_next, self.plan)
                        incs = self._grasped([(gamma_next.p0 - gamma_hat.p0, log_so3(gamma_next.R0 @ gamma_hat.R0.T)),
                                              (pe - jac.end_pose.p, log_so3(Re @ jac.end_pose.R.T))])
                    targets_out = [
                        Pose(g.p + dp, exp_so3(dr) @ g.R) for g, (dp, dr) in zip(grippers, incs, strict=False)
                    ]
                    last_sigma = law.sigma_min
                    gain_pinv_prev = law.gain_pinv
                    model_pts = jac.points
                    cos_pred.append((jac.J @ law.step).reshape(-1, 3))
                else:
                    since_update += 1
                    cos_pred.append(np.zeros_like(target))
                # unsaturated here: the supervisor scales all arms together, keeping the direction
                raw = np.array([pose_twist(g, t, c.translation_gain, c.rotation_gain, math.inf, math.inf)
                                for g, t in zip(grippers, targets_out, strict=False)])
                verdict = sup.filter(raw, grippers, dt)
                twists = verdict.twists
                sup_notes, speed_scale = verdict.notes, verdict.speed_scale
                sigma_min = last_sigma
                t4 = time.perf_counter()
                timing.update(estimation=(t2 - t1) * 1e3, jacobian=(t3 - t2) * 1e3, law=(t4 - t3) * 1e3)
            # cosine similarity of predicted vs measured control-point motion over the window
            if frame.complete and prev_markers is not None and not hold_reason:
                cos_meas.append(frame.markers - prev_markers)
                if len(cos_meas) == len(cos_pred) == c.cosine_window:
                    # prediction made at cycle j shows up in the measurement of cycle j+1: align by one
                    pred = np.sum(list(cos_pred), axis=0).reshape(-1)
                    meas = np.sum(list(cos_meas), axis=0).reshape(-1)
                    if np.linalg.norm(meas) * 1e3 >= c.cosine_min_motion_mm and np.linalg.norm(pred) > 0:
                        cosine = float(pred @ meas / (np.linalg.norm(pred) * np.linalg.norm(meas)))
                        cosines.append(cosine)
            if frame.complete:
                prev_markers = frame.markers.copy()
            stop = sup.stop_check(sigma_min, stale, grippers)
            try:
                if stop:
                    P.robot.stop()
                    twists = np.zeros_like(twists)
                P.robot.command(twists, dt)
            except HardwareError as err:
                P.robot.stop()
                status, reason = "safety_stop", f"robot fault: {err}"
                stop = reason
            t5 = time.perf_counter()
            timing["robot"] = (t5 - t4) * 1e3
            timing["cycle"] = (t5 - t0) * 1e3
            if updated:
                cycle_ms.append((t4 - t0) * 1e3)
            rec = IterationRecord(
                iteration=k, time_s=now, wall_s=time.perf_counter() - t_wall0, errors_mm=errors.tolist(),
                mean_error_mm=mean, max_error_mm=maxe,
                gamma_hat=_gamma_list(gamma_hat) if gamma_hat is not None else [],
                gamma_next=_gamma_list(gamma_next) if gamma_next is not None and not hold_reason else [],
                grippers=[_pose_list(g) for g in grippers], targets=[_pose_list(t) for t in targets_out],
                commands=np.asarray(twists).tolist(), sigma_min=sigma_min, cosine=cosine, gain=gain,
                held=bool(hold_reason), hold_reason=hold_reason, frames_dropped=frame.dropped, timing_ms=timing,
                markers=frame.markers.tolist(), model_points=np.asarray(model_pts).tolist(), event=event,
                updated=updated, frame_seq=frame.seq, frame_age_s=stale, supervisor=sup_notes,
                speed_scale=speed_scale, fold_margin=fold_h, fold_guarded=fold_active, fold_barrier=fold_barrier,
                stiffness_scale=float(getattr(P.estimator, "stiffness_scale", math.nan)),
            )
            self._emit("on_iteration", rec)
            k += 1
            self._k, self._last_mean = k, mean
            now = now + dt if simulated else time.perf_counter() - t_wall0
            self._now = now
            if stop:
                status, reason = "safety_stop", stop
                break
            if frame.complete and not hold_reason:
                if mean < 1.0 and time_to_1mm is None:
                    time_to_1mm = now
                below = below + 1 if mean < task.tolerance_mm else 0
                if below >= task.window:
                    status, reason = STATUS_CONVERGED, f"mean error below {task.tolerance_mm} mm for {task.window} iterations"
                    P.robot.stop()
                    break
                if mean < best * (1.0 - task.stall_ratio):
                    best, best_t = mean, now
                elif guard is not None and fold_barrier and 0 < c.fold_release_s < now - best_t:
                    # the barrier has held the error still: release the guard (and revert to the paper's
                    # integrated targets) — a deadlock never converges, a snap-through may land on
                    # the target's branch. The stall clock restarts for the released loop.
                    guard, end_targets, best_t = None, "integrated", now
                    pending_event = f"fold guard released after {c.fold_release_s:.1f} s without progress"
                elif now - best_t > task.stall_s:
                    reason = (f"stalled: mean error {mean:.2f} mm has not improved by {task.stall_ratio:.0%} for "
                              f"{task.stall_s:.1f} s (the target may be unattainable)")
                    P.robot.stop()
                    break
        if status != "safety_stop":
            P.robot.stop()
        if self.world is not None and self.world.shape is not None:
            self.extra["final_shape"] = shape_points(self.world.shape)
        med = float(np.median(cycle_ms)) if cycle_ms else math.nan
        summary = TrialSummary(
            status=status, reason=reason, iterations=k, final_mean_error_mm=mean, final_max_error_mm=maxe,
            initial_mean_error_mm=self._init_mean, time_to_1mm_s=time_to_1mm, duration_s=now,
            wall_s=time.perf_counter() - t_wall0, object=cfg.object.name, task=cfg.task.name, seed=cfg.seed,
            held_cycles=held_cycles, loop_rate_hz=1e3 / med if med > 0 else math.nan,
            mean_cosine=float(np.mean(cosines)) if cosines else math.nan,
            stiffness_scale=float(getattr(P.estimator, "stiffness_scale", math.nan)), fold_guard_cycles=guard_cycles,
            fold_barrier_cycles=barrier_cycles, snaps=getattr(self.world, "snaps", None),
        )
        for s in self.sinks:
            if isinstance(s, RunWriter):
                s.write_extra("shapes.json", {
                    "target": info["target_shape"], "initial": info["initial_shape"],
                    "final": self.extra.get("final_shape"), "final_markers": frame.markers.tolist(),
                })
        self._emit("on_end", summary)
        return summary


def build_trial(cfg: RunConfig, sinks: list[Sink], control: LoopControl | None = None) -> Trial:
    return Trial(cfg, sinks, control)
