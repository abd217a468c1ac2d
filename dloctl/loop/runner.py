"""The closed loop (paper Algorithm 1), assembled from plugins and from the loop's parts.

perception → estimator → jacobian → law → IVP → supervisor → robot, once per period ``dt_s``; every
cycle emits an :class:`IterationRecord` to the sinks. :meth:`Trial._run` is that cycle and only that:
the parts it composes are each testable alone —

- the task set-up (:func:`dloctl.loop.task.set_up_task`: initial shape, target, plans; frozen),
- the shape step (:class:`dloctl.loop.step.ShapeStep`: Γ̂0, J, eq. (2), the targets),
- the hold and settle policy (:class:`dloctl.loop.policy.HoldPolicy`),
- the stop monitor (:class:`dloctl.loop.stop.StopMonitor`: limits, requests, divergence, progress),
- the retreat along the path since the best error (:mod:`dloctl.loop.retreat`),
- the record builder (:func:`dloctl.loop.record.build_record`).

Time is the :class:`LoopClock`'s: simulated time advances by ``dt_s`` per cycle that was not paused when
the robot simulates (``robot.world``), else it is wall-clock time, paced at ``dt_s`` (``clock=realtime``)
or on the perception's frames (``clock=frame``: a perception that is a :class:`FrameWaiting`); the timers that measure progress
(timeout, stall, the fold guard's release) and the iteration limit run on its *active* time and cycles,
which a pause does not advance. A wall clock starts when cycle 0 does (:meth:`Trial._start_clock`): the
set-up before it (the approach, a t = 0 search before the loop) is on none of its timers.

A pause holds the arms and writes one row per cycle marked ``held``/``hold_reason="paused"``. Under the
simulated clock those cycles are paced at ``dt_s`` on the wall clock (:meth:`LoopClock.wait`): a pause
of a few seconds writes a few hundred rows, not thousands as fast as the machine can (the cycles carry
on so that a display keeps answering and the resume is seen at once); they count towards neither
``task.max_iterations`` nor the timeout, and the simulated time stands still.

Every way a trial ends goes through :meth:`Trial.run`'s clean-up: the arms are stopped, shapes.json
and summary.json are written (best effort), the summary is returned. An interrupt (Ctrl-C, or SIGTERM
turned into ``KeyboardInterrupt`` by the CLI) ends it ``interrupted``; a failed write of the run
directory, ``error`` with the file and the OS error; nothing here re-raises.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from dloctl import registry
from dloctl.config import RunConfig, validate_controller
from dloctl.contracts import (
    AdaptingEstimator,
    DescribingEstimator,
    Frame,
    FrameWaiting,
    ObservingJacobian,
    Pose,
    ReportingRobot,
    RestartingEstimator,
    RestingRobot,
    Robot,
    SimulatingRobot,
    SimulationTruth,
)
from dloctl.control.fold import FoldGuard
from dloctl.control.law import pose_twist
from dloctl.control.safety import Supervisor
from dloctl.errors import ConfigError, DloctlError, EndOfStream, HardwareError
from dloctl.loop.approach import REST_TIMEOUT_S, approach
from dloctl.loop.control import LoopControl
from dloctl.loop.fanout import CLEANUP_ATTEMPTS, Fanout, WriteFailed, retry_interrupted, write_failure
from dloctl.loop.policy import HOLD, RETREAT, UPDATE, HoldPolicy
from dloctl.loop.progress import CosineWindow, DivergenceGuard, LoopClock, ProgressMonitor, ends_distance_mm
from dloctl.loop.record import build_record, shape_points, target_nodes
from dloctl.loop.records import (
    STATUS_ERROR,
    STATUS_INTERRUPTED,
    STATUS_NOT_CONVERGED,
    STATUS_SAFETY_STOP,
    IterationRecord,
    RunSetup,
    TrialSummary,
)
from dloctl.loop.retreat import record_path, retreat_done, return_to_best, start_retreat
from dloctl.loop.setup import build_robot, trial_context
from dloctl.loop.sinks import Sink
from dloctl.loop.state import Acted, LoopState, Sensed, StepResult
from dloctl.loop.step import ShapeStep
from dloctl.loop.stop import Decision, End, StopMonitor
from dloctl.loop.summary import ends_error_of, run_setup, shape_error_of, trial_summary
from dloctl.loop.task import SHAPE_NODES, initial_error_mm, set_up_task
from dloctl.signals import deferred, interrupt_reason, interrupted_by, signal_count
from dloctl.targets import target_document

__all__ = ["Trial", "build_trial", "LoopClock", "ProgressMonitor", "CosineWindow", "CLEANUP_ATTEMPTS",
           "shape_points", "SHAPE_NODES", "Plugins"]


def _joined(*events: str) -> str:
    """Events of one record, in order, the empty ones left out."""
    return "; ".join(e for e in events if e)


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
        self._opened: list[Any] = []  # plugins opened so far (stopped and closed if the set-up fails)
        self.sinks = sinks
        self.fanout = Fanout(sinks)
        c = cfg.controller
        self.control = control or LoopControl(c.gain, c.gain_min, c.gain_max, c.gain_step)
        self.context = ctx = trial_context(cfg)
        self.model, self.marker_s, self.arms, self.base, self.rng = ctx.model, ctx.marker_s, ctx.arms, ctx.base_pose, ctx.rng
        self.extra: dict[str, Any] = {}
        validate_controller(c)
        self.policy = HoldPolicy(c)
        self._approach_to: list[Pose] | None = None  # real arms to drive to task.initial_poses before the loop
        try:
            self._build_plugins()
            mask = np.asarray(self.plugins.jacobian.mask, dtype=bool)  # part of the Jacobian contract
            self.fold_guard = (
                FoldGuard(c.fold_zone, c.fold_floor, c.fold_rate, mask, self.plugins.jacobian, damping=c.damping,
                          ascent_zone=c.fold_ascent_zone, ascent_rate=c.fold_ascent_rate, ascent_cap=c.fold_ascent_cap)
                if c.fold_zone > 0 or c.fold_ascent_zone > 0 else None
            )
            self._open_plugins()
        except BaseException:
            self._release_opened()
            raise

    # ------------------------------------------------------------------ set-up
    def _release_opened(self) -> None:
        """Stop (robots) and close what was opened, newest first; never raises."""
        for p in reversed(self._opened):
            if isinstance(p, Robot):
                with contextlib.suppress(Exception):
                    p.stop()
            with contextlib.suppress(Exception):
                p.close()
        self._opened = []

    def _build_plugins(self) -> None:
        """Build and verify every plugin and set the task up — no I/O on hardware yet: every
        configuration error is found before anything connects or moves (a simulating robot is opened
        first, as its world is the task's). Real devices are opened by :meth:`_open_plugins`."""
        cfg, ctx = self.cfg, self.context
        robot = build_robot(cfg, ctx)
        simulating = isinstance(robot, SimulatingRobot)
        self.world = ctx.world
        if cfg.clock == "sim" and not simulating:
            raise ConfigError(f"clock=sim needs a simulating robot (robot=sim_rod); robot={cfg.robot.name} drives real arms: use clock=realtime (or auto)")
        self.clock_kind = "sim" if cfg.clock == "sim" or (cfg.clock == "auto" and simulating) else \
            "frame" if cfg.clock == "frame" else "realtime"
        hold = str(cfg.controller.restart_hold)  # auto | always | never (dloctl.config.RestartHold)
        if hold == "never" and self.clock_kind != "sim":
            raise ConfigError(f"controller.restart_hold=never needs clock=sim: on a wall clock (clock={self.clock_kind}) the arms are "
                              "held at rest while the estimator searches afresh; use auto or always")
        self.restart_hold = hold == "always" or (hold == "auto" and self.clock_kind != "sim")
        if simulating:
            robot.open()  # a simulation: nothing to connect, and its world is needed to set the task up
            self._opened.append(robot)
        self._set_task(robot if simulating else None)
        perception = registry.build("perception", cfg.perception.name, cfg.perception.params, ctx)
        estimator = registry.build("estimator", cfg.estimator.name, cfg.estimator.params, ctx)
        jacobian = registry.build("jacobian", cfg.jacobian.name, cfg.jacobian.params, ctx)
        if self.clock_kind == "frame" and not isinstance(perception, FrameWaiting):
            raise ConfigError(f"clock=frame needs a perception that signals its frames (optitrack, sim); perception="
                              f"{cfg.perception.name} does not: use clock=realtime (or auto, or sim with a simulating robot)")
        # capabilities, checked once here (never per cycle)
        self.frame_waiting = self.clock_kind == "frame"
        self.t0_search = str(cfg.task.t0_search)  # auto | before_loop | in_loop (dloctl.config.T0Search)
        self.adapting = isinstance(estimator, AdaptingEstimator)
        self.describing = isinstance(estimator, DescribingEstimator)
        self.reporting = isinstance(robot, ReportingRobot)
        self.observing = isinstance(jacobian, ObservingJacobian)
        d = cfg.controller.divergence
        self.retracing = cfg.task.return_to_best or (d.enabled and d.retreat)  # the path since the best error is kept
        self.plugins = Plugins(perception, estimator, jacobian, robot)
        self.stepper = ShapeStep(cfg.controller, self.model, self.marker_s, self.arms, self.task, estimator, jacobian, self.adapting)

    def _set_task(self, sim: Any) -> None:
        """Set the task up (:func:`set_up_task`; ``sim``: the simulating robot, None on hardware)."""
        self.task = task = set_up_task(self.cfg.task, self.cfg.object.name, self.model, self.marker_s, self.rng, self.base, sim)
        self.target, self.target_shape = task.target, task.target_shape
        self._target_nodes = target_nodes(task.target_shape)  # the trace's per-cycle whole-shape error
        self.target_poses: list[Pose] = list(task.target_poses)
        # convergence waits for the ends too when the null-space step drives them to the target's poses
        self._judges_ends = self.cfg.controller.shape_gain > 0 and bool(self.target_poses)
        self.initial_shape = task.initial_shape
        self.plan, self.shape_plan = task.plan, task.shape_plan
        if task.approach_to is not None:
            self._approach_to = list(task.approach_to)  # driven there at the start of run(), under its clean-up

    def _open_plugins(self) -> None:
        """Connect the robot, then the perception (HardwareError: the set-up ends, what was opened is
        stopped and closed)."""
        for p in (self.plugins.robot, self.plugins.perception):
            if p not in self._opened:
                p.open()
                self._opened.append(p)
            if p is self.plugins.robot and self.context.initial_poses is None:
                # where the grippers are as perception connects: e.g. the s = 0 end a marker tracker
                # orders the cable's markers from
                self.context.initial_poses = list(self.plugins.robot.grippers())

    def _estimated_model(self) -> dict[str, Any] | None:
        """A DescribingEstimator's model unknowns for the summary (None: not one, or it cannot say now)."""
        est = self.plugins.estimator
        if not self.describing:
            return None
        try:
            return dict(est.model_unknowns())
        except Exception:  # noqa: BLE001  # the summary of a trial that crashed must still be written
            return None

    def _stiffness_scale(self) -> float:
        est = self.plugins.estimator
        return float(est.stiffness_scale) if self.adapting else math.nan

    # ------------------------------------------------------------------ run and clean-up
    def run(self) -> TrialSummary:
        """Run the trial to its end and return its summary; never raises for the trial's outcome.

        Ends: converged / not_converged / safety_stop from the loop; ``interrupted`` on a
        ``KeyboardInterrupt`` anywhere in it (reason from :func:`dloctl.signals.interrupt_reason`,
        e.g. "interrupted by SIGTERM") or a :meth:`LoopControl.request_interrupt`; ``error`` when the
        run directory cannot be written (the reason names the file and the OS error, no traceback) or
        anything else raised (with its traceback unless it is a ``DloctlError``). In every case the
        arms are stopped first, then shapes.json and summary.json are written (see :meth:`_finish`).
        """
        t_wall0 = time.perf_counter()
        self._signals_at_start = signal_count()
        c = self.cfg.controller
        self.monitor = StopMonitor(self.cfg.task, c, self.control, self._signals_at_start)
        self._state = st = LoopState(
            clock=self._loop_clock(t_wall0),
            progress=ProgressMonitor(self.cfg.task.tolerance_mm, self.cfg.task.window, self.cfg.task.stall_s,
                                     self.cfg.task.stall_ratio, c.fold_release_s,
                                     self.cfg.task.end_tolerance_mm if self._judges_ends else math.nan),
            cosines=CosineWindow(c.cosine_window, c.cosine_min_motion_mm), guard=self.fold_guard, end_targets=c.end_targets,
            divergence=DivergenceGuard(d.margin_mm, d.margin_ratio, d.cosine_below, d.cosine_cycles, d.recover_s,
                                       d.slow_factor, d.hold_s) if (d := c.divergence).enabled else None,
        )
        self._setup: RunSetup | None = None
        writer_ok = True
        try:
            try:
                if self._approach_to is not None:
                    approach(self.plugins.robot, self._approach_to, self.cfg.task, c, self.model.length, self.arms, self.base)
                status, reason = self._run(st, t_wall0)
                summary = self._summary(status, reason, t_wall0)
            except KeyboardInterrupt:
                self._stop_arms()
                summary = self._summary(STATUS_INTERRUPTED, interrupt_reason(), t_wall0)
            except EndOfStream as err:  # a recording ran out: the trial ends there, not as a fault
                self._stop_arms()
                summary = self._summary(STATUS_NOT_CONVERGED, f"end of stream: {err}", t_wall0)
            except HardwareError as err:  # a robot or sensor fault (reflex, lost connection): every arm stops
                self._stop_arms()
                summary = self._summary(STATUS_SAFETY_STOP, f"hardware fault: {err}", t_wall0)
            except WriteFailed as err:
                self._stop_arms()
                writer_ok = False
                summary = self._summary(STATUS_ERROR, f"run directory write failed: {write_failure(err.err)}", t_wall0)
            except Exception as err:  # a crashed trial still writes why
                self._stop_arms()
                if interrupted_by(err, self._signals_at_start):
                    # an interrupt raised inside compiled code surfaces as SystemError with the
                    # KeyboardInterrupt in its chain: it is an interrupt, not a crash
                    summary = self._summary(STATUS_INTERRUPTED, interrupt_reason(), t_wall0)
                else:
                    summary = self._summary(STATUS_ERROR, f"{type(err).__name__}: {err}", t_wall0,
                                            "" if isinstance(err, DloctlError) else traceback.format_exc())
            return self._finish(summary, writer_ok)
        finally:
            for p in (self.plugins.perception, self.plugins.robot):
                with contextlib.suppress(Exception):  # closing must not mask the trial's outcome
                    p.close()

    def _stop_arms(self) -> None:
        """``robot.stop()`` (idempotent), retried if an interrupt hits it; a failing stop is reported on
        stderr and does not hide the trial's outcome."""
        def stop() -> None:
            try:
                self.plugins.robot.stop()
            except Exception as err:  # noqa: BLE001  # the summary must still be written
                print(f"dloctl: error: stopping the arms failed: {type(err).__name__}: {err}", file=sys.stderr)
        retry_interrupted(stop)

    def _summary(self, status: str, reason: str, t_wall0: float, tb: str = "") -> TrialSummary:
        """The summary of the trial as far as it got (also for a trial cut short)."""
        wall_s = time.perf_counter() - t_wall0
        world = self.world
        return trial_summary(status, reason, tb, self._state, self.cfg, wall_s, self.clock_kind,
                             snaps=world.snaps if world is not None else None, stiffness_scale=self._stiffness_scale(),
                             estimated_model=self._estimated_model(),
                             shape_error=self._shape_error(world))

    def _shape_error(self, world: Any) -> dict[str, Any]:
        """summary.json's whole-shape fields: against the target shape where both are known (simulation);
        else, with the target's end poses known, the ends' errors from the grippers' last poses (on hardware
        the rest is not measured)."""
        if world is not None and self.target_shape is not None:
            return shape_error_of(world.shape, self.target_shape)
        return ends_error_of(self._state.grippers or [], self.target_poses, self.arms) if self.target_poses else {}

    def _finish(self, summary: TrialSummary, writer_ok: bool) -> TrialSummary:
        """Stop the arms, write shapes.json (if the run directory still takes writes) and summary.json,
        tell the displays; returns the summary as written.

        A write that fails here turns the outcome into ``error`` (the run directory is incomplete) with the
        file and the OS error in the reason; if summary.json itself cannot be written, one line on stderr
        says so. Interrupts during the clean-up: under ``dloctl run`` a second SIGINT/SIGTERM only prints
        a note (``dloctl.signals.signals_as_interrupt``); any ``KeyboardInterrupt`` that does arrive
        restarts the step it hit (stopping the arms, writing summary.json) up to ``CLEANUP_ATTEMPTS``
        times in all and skips shapes.json, so the summary is written unless interrupts keep coming.
        """
        self._stop_arms()
        st = self._state
        if self.world is not None and self.world.shape is not None:
            self.extra["final_shape"] = shape_points(self.world.shape)
        if writer_ok and self._setup is not None:
            files: list[tuple[str, Any]] = [("shapes.json", {
                "target": self._setup.target_shape, "initial": self._setup.initial_shape,
                "final": self.extra.get("final_shape"), "final_markers": None if st.markers is None else st.markers.tolist(),
            })]
            if st.markers is not None and np.all(np.isfinite(st.markers)):
                # the shape this run ended in, as a target file another run can reach again
                # with the grippers' poses read in the same cycle (a task.target=file run then knows its end poses)
                ends = st.grippers if st.grippers and all(np.all(np.isfinite(g.p)) and np.all(np.isfinite(g.R)) for g in st.grippers) else None
                files.append(("final_target.json", target_document(self.cfg.object.name, self.marker_s.tolist(), st.markers, ends,
                                                                   shape=self.extra.get("final_shape"))))
            summary = self.fanout.write_files(summary, files)
        return self.fanout.end(summary)

    # ------------------------------------------------------------------ the cycle (Algorithm 1)
    def shape_step(self, st: LoopState, frame: Frame, grippers: list[Pose], gain: float, timing: dict[str, float],
                   t1: float) -> StepResult:
        """The shape step (:class:`ShapeStep`) on this trial's state."""
        return self.stepper(st, frame, grippers, gain, timing, t1)

    def _setup_of(self, st: LoopState, frame: Any) -> RunSetup:
        """setup.json's content (:func:`~dloctl.loop.summary.run_setup`), typed as a reader of the file gets it
        (``RunSetup.from_dict`` of its on-disk mapping: NaN for null), so live and replayed sinks see
        the same setup."""
        robot = self.plugins.robot
        grippers = robot.grippers()
        truth = robot.truth() if isinstance(robot, SimulationTruth) else None
        return run_setup(self.cfg, self.task, self.marker_s, self.arms, self.model.length, self.clock_kind, st,
                         frame.markers, grippers, truth)

    def _run(self, st: LoopState, t_wall0: float) -> tuple[str, str]:
        """The loop, Algorithm 1's cycle once per period: read (frame, grippers), update (hold / retreat /
        track, or the shape step: Γ̂0, J, eq. (2), targets; then the supervisor), write (the command),
        record; then the stop monitor decides how it goes on. Returns (status, reason); raises whatever a
        plugin or the run writer raised."""
        c = self.cfg.controller
        sup = Supervisor(c.safety, self.model.length, self.arms, self.base)
        self._begin(st)
        est = self.plugins.estimator
        hooked = self.restart_hold and isinstance(est, RestartingEstimator)
        if hooked:
            est.on_restart = lambda: self._hold_for_search(st, sup)
        try:
            return self._cycles(st, sup, t_wall0)
        finally:
            if hooked:
                est.on_restart = None  # a later search (a test, a benchmark reusing the estimator) holds nothing of this trial

    def _cycles(self, st: LoopState, sup: Supervisor, t_wall0: float) -> tuple[str, str]:
        """The cycles of :meth:`_run` until the stop monitor or a limit ends them."""
        while True:
            end = self._before_cycle(st)
            if end is not None:
                return end.status, end.reason
            seen = self._sense(st)
            done = self._update(st, seen, sup)
            self._write(st, seen, done, sup)
            rec = self._record(st, seen, done, t_wall0)
            rec.period_s = st.clock.wait(seen.paused)  # realtime: sleeps to the next period's start
            rec.overrun = st.clock.last_overrun
            with deferred():  # the record and its count together: a signal lands before or after both
                self.fanout.emit("on_iteration", rec)
                st.k += 1
            st.clock.tick(seen.paused)
            end = self._after_cycle(st, seen, done)
            if end is not None:
                return end.status, end.reason

    def _hold_for_search(self, st: LoopState, sup: Supervisor) -> None:
        """The estimator is about to search afresh inside this cycle (``RestartingEstimator.on_restart``:
        a restart, the re-estimation after a reset; hundreds of ms): the arms are brought to rest first
        (a ``RestingRobot`` waits up to REST_TIMEOUT_S for its motions to end, any other robot holds), and
        the supervisor starts from rest, so the cycle's command ramps up from zero. Not before the loop
        has commanded any motion (the t = 0 search in cycle 0, or later after held cycles). The next
        record's event says so. A robot fault here is kept in ``st.hold_fault`` and raised again after
        the estimator's update (an estimator may catch DloctlError around its search)."""
        if not st.commanded:
            return
        robot = self.plugins.robot
        t = time.perf_counter()
        rested: bool | None = None  # None: a robot that cannot tell
        try:
            if isinstance(robot, RestingRobot):
                rested = robot.hold_until_rest(REST_TIMEOUT_S)
            else:
                robot.hold()
        except HardwareError as err:  # raised again after the estimator's update, whatever the estimator catches
            st.hold_fault = err
            raise
        sup.hold()
        st.restart_holds += 1
        waited = "" if st.clock.simulated else f" after {(time.perf_counter() - t) * 1e3:.0f} ms"
        note = ("the arms held for the estimator's fresh search" + (f", at rest{waited}" if rested else
                f", not at rest{waited} (searching anyway)" if rested is False else ""))
        st.pending_event = _joined(st.pending_event, note)

    def _loop_clock(self, t_wall0: float) -> LoopClock:
        """The loop's clock (``clock_kind``: sim / realtime / frame), started at ``t_wall0``
        (``time.perf_counter`` [s]; a wall clock's loop time 0)."""
        return LoopClock(self.clock_kind == "sim", self.cfg.controller.dt_s, t_wall0, paced=self.clock_kind == "realtime",
                         frame_wait=self.plugins.perception.wait_frame if self.frame_waiting else None)

    def _begin(self, st: LoopState) -> None:
        """The set-up's frame: the initial error, the t = 0 search on it if that runs before the loop
        (``task.t0_search``), setup.json (to the sinks' ``on_start``); then the loop's clock starts
        (:meth:`_start_clock`)."""
        clock = st.clock
        frame = self.plugins.perception.read(clock.now)
        read_at = math.nan if clock.simulated else clock.wall()  # wall [s] of the set-up's read
        st.markers = frame.markers
        st.init_mean = initial_error_mm(self.target, frame.markers) if frame.complete else math.nan
        # a real-time cycle 0 finds Γ̂0 ready (ShapeStep.prepare on this frame); a simulated one keeps its search
        before = self.t0_search == "before_loop" or (self.t0_search == "auto" and self.clock_kind != "sim")
        prepared = before and self.stepper.prepare(st, frame, self.plugins.robot.grippers(), self.plugins.robot.wrenches())
        search_s = clock.wall() - read_at if prepared and not clock.simulated else math.nan
        self._setup = dataclasses.replace(self._setup_of(st, frame), t0_before_loop=prepared, restart_hold=self.restart_hold)
        self.fanout.emit("on_start", self._setup)
        self._start_clock(st, frame, read_at, search_s)

    def _start_clock(self, st: LoopState, frame: Frame, read_at: float, search_s: float) -> None:
        """Cycle 0 starts now. A wall clock is restarted here, so what came before — the approach to the
        initial poses, the t = 0 search before the loop (``search_s`` [s], NaN if it did not run there), the
        sinks' start — is on none of the loop's timers: not the frame age the supervisor stops on, nor the
        timeout, stall and hold timers, nor cycle 0's time (``first_cycle_s``) and the periods.

        The set-up's frame (read at wall time ``read_at`` [s]) stays the newest seen, at its read time on
        the new clock (before 0): cycle 0 reads a frame as every cycle does; a new one is new at 0, and
        one the perception serves again (no newer frame came during the search) is as old as it is — past
        ``controller.safety.stale_timeout_s``, the supervisor stops the arms in cycle 0. The search's frame
        only seeds Γ̂0. The simulated clock is left as it was (its time is not the wall's): cycle 0's frame
        counts as new, and simulated trials stay the same bit for bit."""
        if st.clock.simulated:
            st.last_seq, st.last_new_frame_t = -1, st.clock.now
            return
        start = st.clock.wall()
        st.clock = self._loop_clock(start)
        st.last_seq, st.last_new_frame_t = frame.seq, read_at - start
        if math.isfinite(search_s):
            st.pending_event = f"t = 0 search before the loop: {search_s:.3f} s (the loop's clock started after it)"

    def _before_cycle(self, st: LoopState) -> End | None:
        """The limits (which wait while the arms return to the best poses to end there), then the
        operator's requests."""
        if not st.retreat_end:
            p = st.progress
            end = self._apply(st, self.monitor.limit(st.clock.active_cycles, st.clock.active, st.mean, p.waiting_for_ends, p.ends_mm))
            if end is not None:
                return end
        return self.monitor.requested()

    def _sense(self, st: LoopState) -> Sensed:
        """Read: the frame (its age), the grippers with their wrenches, the plugins' events; the gain
        and what the hold policy makes of it all; the marker errors [mm]."""
        P, clock = self.plugins, st.clock
        now = clock.now
        t0 = time.perf_counter()
        frame = P.perception.read(now)
        st.markers = frame.markers
        t1 = time.perf_counter()
        grippers = st.grippers = P.robot.grippers()
        st.wrenches = P.robot.wrenches()  # the same instant as the poses: what a force-torque estimator reads
        stale = self._frame_age(st, frame, now)
        event = self._events(st, frame, grippers)
        gain = self._gain(st)
        paused = self.control.paused
        hold = self.policy.hold_reason(paused, frame.complete, clock.active, st.hold_until)
        retreating = st.retreat_to is not None and not hold
        errors = np.linalg.norm(self.target - frame.markers, axis=1) * 1e3 if frame.complete else np.full(len(self.target), np.nan)
        if frame.complete:
            finite = bool(np.all(np.isfinite(errors)))
            hold = self.policy.error_hold(hold, finite)
            if finite:
                st.mean, st.maxe = float(errors.mean()), float(errors.max())
        return Sensed(now, t0, t1, frame, grippers, stale, event, gain, paused, hold, retreating, errors)

    @staticmethod
    def _frame_age(st: LoopState, frame: Frame, now: float) -> float:
        """Age [s]: since the last new frame, or since the frame's capture (its stamp, on the loop's
        clock) if that is older — a sensor that re-sends old data under new numbers is stale too."""
        if frame.seq != st.last_seq:
            st.last_new_frame_t = now
            st.last_seq = frame.seq
        stale = now - st.last_new_frame_t
        if math.isfinite(frame.stamp_s):
            stale = max(stale, now - frame.stamp_s)
        return stale

    def _events(self, st: LoopState, frame: Frame, grippers: list[Pose]) -> str:
        """This cycle's event text: the operator's, the loop's pending one, the estimator's and the
        Jacobian's (an observing one learns here from the measured response since the last cycle)."""
        found = self.plugins.estimator.take_events() if self.describing else ""
        learned = ""
        if self.observing:
            if frame.complete:
                self.plugins.jacobian.observe(grippers, frame.markers, st.jac_prev)
            learned = self.plugins.jacobian.take_events()
        event = _joined(self.control.take_events(), st.pending_event, found, learned)
        st.pending_event = ""
        return event

    def _gain(self, st: LoopState) -> float:
        """The operator's gain, lowered by the divergence guard and by each retreat (at most twice)."""
        gain = self.control.gain
        if st.divergence is not None:
            gain *= st.divergence.gain_factor
            if st.retreats:  # each retreat lowers the gain for the rest of the trial
                gain *= self.cfg.controller.divergence.slow_factor ** min(st.retreats, 2)
        return gain

    def _update(self, st: LoopState, seen: Sensed, sup: Supervisor) -> Acted:
        """Update: hold, or the targets (retreat / shape step / track) through the supervisor; then the
        cosine of predicted vs measured control-point motion over the window."""
        done = Acted(np.zeros(0), StepResult(np.full_like(self.target, np.nan), seen.t1),
                     {"perception": (seen.t1 - seen.t0) * 1e3}, seen.event)
        mode = self.policy.mode(seen.hold_reason, seen.retreating, seen.grippers, st.targets_out, st.since_update,
                                st.gamma_hat is not None)
        if mode == HOLD:
            done.twists = sup.hold()
            self.plugins.robot.hold()
            st.held_cycles += 1
        else:
            self._targets(st, seen, done, mode)
            if st.hold_fault is not None:  # the hold before a fresh search found a fault: the trial ends on it
                raise st.hold_fault
            self._supervise(st, seen, done, sup)
            done.sigma_min = st.last_sigma
        done.t_updated = time.perf_counter()
        frame = seen.frame
        if not seen.hold_reason:
            done.timing["law"] = (done.t_updated - done.step.t3) * 1e3  # law, fold guard, targets and supervisor
            if frame.complete and st.prev_markers is not None:
                done.cosine = st.cosines.measure(frame.markers - st.prev_markers)
        if frame.complete:
            st.prev_markers = frame.markers.copy()
        return done

    def _targets(self, st: LoopState, seen: Sensed, done: Acted, mode: str) -> None:
        """The arms' targets: the poses of the retreat's waypoint, a shape step's, or the previous ones
        (tracked until the arms settle)."""
        if mode == UPDATE:
            done.updated = True
            done.step = self.shape_step(st, seen.frame, seen.grippers, seen.gain, done.timing, seen.t1)
            return
        if mode == RETREAT:  # back to the best poses: no shape step, the targets are those poses
            assert st.retreat_to is not None
            st.targets_out = st.retreat_to
        else:
            st.since_update += 1
        done.step.t3 = time.perf_counter()
        done.timing.update(estimation=(done.step.t3 - seen.t1) * 1e3, jacobian=0.0)
        st.cosines.predict(np.zeros_like(self.target))

    def _supervise(self, st: LoopState, seen: Sensed, done: Acted, sup: Supervisor) -> None:
        """Eq. (3)'s twists to the targets, limited by the supervisor (a faulty step: none, the arms stop)."""
        c = self.cfg.controller
        if done.step.fault:
            # the supervisor would refuse it too; stop here and say what was non-finite
            done.twists, done.stop = sup.hold(), f"{done.step.fault} at iteration {st.k}: the arms were stopped"
            done.event = _joined(done.event, done.stop)
            return
        # unsaturated here: the supervisor scales all arms together, keeping the direction
        raw = np.array([pose_twist(g, t, c.translation_gain, c.rotation_gain, math.inf, math.inf)
                        for g, t in zip(seen.grippers, st.targets_out, strict=False)])
        verdict = sup.filter(raw, seen.grippers, c.dt_s)
        done.twists, done.stop = verdict.twists, verdict.stop_reason
        done.sup_notes, done.speed_scale = verdict.notes, verdict.speed_scale

    def _write(self, st: LoopState, seen: Sensed, done: Acted, sup: Supervisor) -> None:
        """Write: the supervisor's last word (σ_min, frame age, workspace), the command for one period,
        the wrenches and the robot's status; the cycle's timings and latency."""
        P, clock = self.plugins, st.clock
        done.stop = done.stop or sup.stop_check(done.sigma_min, seen.stale, seen.grippers)
        try:
            if done.stop:
                P.robot.stop()
                done.twists = np.zeros_like(done.twists)
            # the twists hold for one period dt_s: the supervisor limited them for that long (a
            # paused simulation does not advance: its clock stands still)
            P.robot.command(done.twists, 0.0 if seen.paused and clock.simulated else self.cfg.controller.dt_s)
            st.commanded = st.commanded or bool(np.any(done.twists))
            done.t_sent = time.perf_counter()
        except HardwareError as err:
            P.robot.stop()
            done.stop = f"robot fault: {err}"
        # the wrenches read with this cycle's gripper poses (one read per cycle: a sensor's newest sample)
        done.wrenches = [] if st.wrenches is None else np.asarray(st.wrenches, dtype=float).tolist()
        done.robot_status = P.robot.status() if self.reporting else {}
        t5 = time.perf_counter()
        # capture -> command out: the frame's age when read (its stamp is on the loop's clock) plus
        # the cycle up to the command; only on the wall clock (a simulated stamp is not wall time)
        frame = seen.frame
        if not clock.simulated and done.t_sent is not None and math.isfinite(frame.stamp_s):
            done.command_latency_ms = ((seen.now - frame.stamp_s) + (done.t_sent - seen.t0)) * 1e3
        done.timing["robot"] = (t5 - done.t_updated) * 1e3
        done.timing["cycle"] = (t5 - seen.t0) * 1e3
        if done.updated:
            st.cycle_ms.append((done.t_updated - seen.t0) * 1e3)

    def _record(self, st: LoopState, seen: Sensed, done: Acted, t_wall0: float) -> IterationRecord:
        """This cycle's record (:func:`build_record`)."""
        wall_s = time.perf_counter() - t_wall0
        world_shape = self.world.shape if self.world is not None else None
        return build_record(st, seen, done, wall_s=wall_s, simulated=st.clock.simulated, world_shape=world_shape,
                            stiffness_scale=self._stiffness_scale(),
                            jacobian_status=self.plugins.jacobian.status() if self.observing else {},
                            target=self._target_nodes)

    def _after_cycle(self, st: LoopState, seen: Sensed, done: Acted) -> End | None:
        """The monitors after the command: a stop, the retreat's progress, the best error, the
        divergence guard and the progress monitor (only on a complete, unheld measurement)."""
        if (end := self.monitor.safety(done.stop)) is not None:
            return end
        if seen.retreating:
            return self._retreat_step(st, seen.grippers)
        if not seen.frame.complete or seen.hold_reason:
            return None
        if self.retracing:
            record_path(st, seen.grippers)
        elif st.mean < st.best_mean:  # the summary's best error (NaN compares False)
            st.best_mean = st.mean
        if (dv := st.divergence) is not None:
            reaction = dv.observe(st.mean, st.clock.active, done.cosine)
            decision = self.monitor.divergence(reaction, dv, st.mean)
            if decision.retreat:
                st.pending_event = _joined(st.pending_event, start_retreat(st, reaction, dv, st.clock.active, self.cfg.controller.divergence,
                                                                           self.plugins.robot.grippers))
                return None
            if (end := self._apply(st, decision)) is not None:
                return end
        ends_mm = ends_distance_mm(seen.grippers, self.target_poses) if self._judges_ends else math.nan
        verdict = st.progress.observe(st.mean, st.clock.active, done.step.fold_barrier, ends_mm)
        # what holds the arms back (a robot's range_end), read only for a stall's reason
        limited = tuple(str(x) for x in done.robot_status.get("range_end", ())) if verdict == ProgressMonitor.STALLED else ()
        return self._apply(st, self.monitor.progress(verdict, st.mean, ends_mm, st.progress.ends_stalled, limited))

    def _retreat_step(self, st: LoopState, grippers: list[Pose]) -> End | None:
        """A retreat's cycle: on to the next waypoint; once back (or out of time), end the trial if the
        retreat was to end it, else re-estimate from the shape it is back at."""
        if not retreat_done(st, grippers, st.clock.active):
            return None
        if st.retreat_end:
            return self.monitor.retreat_over(st.clock.active < st.retreat_until, st.retreat_end, st.best_mean, st.mean)
        st.retreat_to, st.gamma_hat = None, None
        st.pending_event = _joined(st.pending_event, f"retreat done: mean error {st.mean:.2f} mm (best {st.best_mean:.2f} mm); re-estimating")
        return None

    def _apply(self, st: LoopState, d: Decision) -> End | None:
        """Carry a monitor's decision out; the End if the trial ends now (a not-converged end more than
        the margin above the best error may first return the arms to the poses of the best error)."""
        if d.end is not None:
            if d.may_return and (event := return_to_best(st, d.end.reason, st.clock.active, self.cfg.task,
                                                         self.plugins.robot.grippers)):
                st.pending_event = event
                return None
            return d.end
        if d.reestimate:
            st.gamma_hat = None  # the next cycle re-estimates from scratch (the estimator's initialize)
        if d.hold_s is not None:
            st.hold_until = st.clock.active + d.hold_s
        if d.release_guard:
            st.guard, st.end_targets = None, "integrated"
        if d.event:
            st.pending_event = _joined(st.pending_event, d.event)
        return None


def build_trial(cfg: RunConfig, sinks: list[Sink], control: LoopControl | None = None) -> Trial:
    return Trial(cfg, sinks, control)
