"""The shape step (paper Algorithm 1, lines 3–7): estimate Γ̂0, compute the Jacobian, take eq. (2)'s
step (with the whole-shape null-space term, the fold guard, a probing Jacobian's trust and the trust
region) and turn Γ0,k+1 into the grippers' target poses.

Frames and units: marker errors and positions are world-frame [m]; Γ0 is the rod's base state (p0 [m],
R0, n0 [N], m0 [N m]); gripper targets are world-frame poses. Times in ``timing`` are [ms].
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, TypeVar

import numpy as np

from dloctl.config import ControllerConfig, ServoLaw
from dloctl.contracts import EstimatorInput, Frame, JacobianResult, ObservingJacobian, Pose, SensitivityEstimator, SensitivityJacobian
from dloctl.control.adaptive import gripper_map
from dloctl.control.fold import fold_margin
from dloctl.control.law import LawStep, end_rows, null_space_step, shape_step
from dloctl.control.linalg import force_moment_sigmas
from dloctl.control.response import ResponseMap
from dloctl.control.servo import MODEL, PROBE, SERVO, MeasuredServo
from dloctl.loop.state import LoopState, StepResult
from dloctl.loop.task import SHAPE_NODES, TrialTask
from dloctl.rod import Gamma0
from dloctl.rod.ivp import PlanCache, positions_at
from dloctl.rod.so3 import exp_so3, log_so3

__all__ = ["ShapeStep", "finite"]

_T = TypeVar("_T")
PLAN_CACHE_SIZE = 16  # grid layouts whose plans are kept (a trial meets a handful)


def finite(*arrays: Any) -> bool:
    """All elements finite. A sum is NaN or ±inf as soon as one element is (and also, conservatively,
    when finite elements near 1e308 overflow), so one running sum decides."""
    total = 0.0
    for a in arrays:
        total += a.sum()  # the method: ~1 us per small array, a third of np.all(np.isfinite(...))
    return math.isfinite(total)


class ShapeStep:
    """The shape step of one trial: its controller settings, configured model, task and plugins
    (``estimator``, ``jacobian``; ``adapting``: the estimator exposes an adapted ``model``)."""

    def __init__(self, controller: ControllerConfig, model: Any, marker_s: np.ndarray, arms: int, task: TrialTask,
                 estimator: Any, jacobian: Any, adapting: bool) -> None:
        self.c, self.model, self.marker_s, self.arms = controller, model, marker_s, arms
        self.target, self.target_poses = task.target, list(task.target_poses)
        self.estimator, self.jacobian, self.adapting = estimator, jacobian, adapting
        self.plan, self.shape_plan = task.plan, task.shape_plan
        # the control points' and the drawing's plans per grid layout (an adapted model built each cycle
        # shares its layout with the configured model's or with the last cycle's)
        self._marker_plans = PlanCache(model, marker_s, PLAN_CACHE_SIZE, plan=self.plan)
        self._shape_plans = PlanCache(model, np.linspace(0.0, model.length, SHAPE_NODES), PLAN_CACHE_SIZE, plan=self.shape_plan)
        # the measured-response servo (controller.servo): near the target, a stalled model law hands over
        self.servo = MeasuredServo(controller.servo, arms, len(marker_s), model.length) if controller.servo.enabled else None
        # the object's map from the loop's own motion (controller.response): eq. (2) steps with it where
        # the model's map mispredicts; not with a Jacobian that learns its own map (jacobian=adaptive), nor
        # in a cycle whose Jacobian already carries another map than the model's (jacobian=oracle)
        self.response = ResponseMap(controller.response, arms, len(marker_s), model.length, dt_s=controller.dt_s,
                                    gains=(controller.translation_gain, controller.rotation_gain),
                                    accel_limits=(controller.safety.max_accel_m_s2, controller.safety.max_angular_accel_rad_s2),
                                    ) if controller.response.enabled and not isinstance(jacobian, ObservingJacobian) else None
        # an estimator that reads model-parameter columns at its estimate, and a Jacobian whose pass can
        # carry them (the fit's exact columns with the analytic Jacobian): one pass for both
        self._carries = isinstance(estimator, SensitivityEstimator) and isinstance(jacobian, SensitivityJacobian)

    def plans_for(self, model: Any) -> tuple[Any, Any]:
        """The control-point and drawing plans for ``model`` (:class:`~dloctl.rod.ivp.PlanCache`): the
        configured model's when its integration grid has the same nodes (an adapted copy usually has),
        else planned anew once per layout (a plan locates arclengths on one grid)."""
        return self._marker_plans.for_model(model), self._shape_plans.for_model(model)

    def grasped(self, ends: list[_T]) -> list[_T]:
        """Of the (s = 0, s = L) ends' increments or poses, those an arm holds: both, or only s = L with one arm."""
        return ends[1:] if self.arms == 1 else ends

    def end_increments(self, step: np.ndarray, jac: JacobianResult) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per grasped end, the linearised increment (Δp, Δθ) of eq. (2)'s step: ΔΓ0's own p0, θ0 at
        s = 0, J_end ΔΓ0 at s = L (only the latter with one arm)."""
        assert jac.J_end is not None
        d_end = jac.J_end @ step
        return self.grasped([(step[:3], step[3:6]), (d_end[:3], d_end[3:])])

    def limit_step(self, law: LawStep, incs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[LawStep, float]:
        """Scale eq. (2)'s step so no grasped end's linearised increment exceeds the trust region.
        Returns the step and the factor applied (1.0: unchanged)."""
        c = self.c
        max_t = c.step_limit * c.safety.max_speed_m_s / c.translation_gain
        max_r = c.step_limit * c.safety.max_angular_speed_rad_s / c.rotation_gain
        factor = 1.0
        for dp, dr in incs:  # the norms as np.linalg.norm computes them (sqrt of the dot), without its overhead
            factor = min(factor, max_t / max(math.sqrt(float(dp @ dp)), 1e-300),
                         max_r / max(math.sqrt(float(dr @ dr)), 1e-300))
        if factor >= 1.0:
            return law, 1.0
        return LawStep(law.step * factor, law.gain_pinv * factor, law.sigmas), factor

    def __call__(self, st: LoopState, frame: Frame, grippers: list[Pose], gain: float, timing: dict[str, float], t1: float) -> StepResult:
        """Estimate Γ̂0, take eq. (2)'s step (fold guard, trust region) and set the arms' targets; the
        estimation (since ``t1``, the end of perception) and Jacobian times go into ``timing`` [ms]. A
        non-finite Γ̂0, step or target leaves Γ0,k+1 and the targets as they were and is returned as the
        step's ``fault``."""
        st.since_update = 0
        fresh = st.gamma_hat is None  # the estimator initialises: at the start, or re-estimating
        eps = (self.target - frame.markers).reshape(-1)
        gamma_hat, model = self._estimate(st, frame, grippers, eps)
        t2 = time.perf_counter()
        timing["estimation"] = (t2 - t1) * 1e3
        if not finite(gamma_hat.p0, gamma_hat.R0, gamma_hat.n0, gamma_hat.m0):
            timing["jacobian"] = 0.0
            return StepResult(np.full_like(self.target, np.nan), t2, fault="non-finite estimate Γ̂0 from the estimator")
        st.gamma_hat = gamma_hat
        plan, shape_plan = self.plans_for(model)
        jac = self._jacobian(model, gamma_hat, plan, shape_plan)
        st.jac_prev = jac
        t3 = time.perf_counter()
        timing["jacobian"] = (t3 - t2) * 1e3
        out = StepResult(jac.points, t3)
        # the model's whole rod at Γ̂0 for the trace: from the Jacobian's pass when it carried the points
        out.model_shape = jac.shape_points if jac.shape_points is not None else positions_at(model, gamma_hat, shape_plan)[0]
        if not finite(jac.J) or (jac.J_end is not None and not finite(jac.J_end)):
            out.fault = "non-finite Jacobian from the model at the estimate Γ̂0"
            return out
        law_jac = jac
        if self.response is not None and jac.J_end is not None and jac.J_model is None:
            self.response.observe(grippers, frame.markers, frame.seq)
            J_u = self.response.fit(gripper_map(jac.model_J, jac, self.arms))
            if J_u is not None:
                st.response_cycles += 1
                if not finite(J_u):
                    out.fault = "non-finite map from the measured response (controller.response)"
                    return out
                law_jac = dataclasses.replace(jac, J=J_u @ end_rows(jac.J_end, self.arms), J_model=jac.model_J)
        if self.servo is not None:
            try:
                servo_targets = self._servo(st, frame, grippers, eps, gain, jac, fresh)
            except np.linalg.LinAlgError as err:
                out.fault = f"the servo's least squares failed ({err})"
                return out
            out.servo, st.servo_probes = self.servo.mode, self.servo.probes
            if servo_targets is not None:  # probing, or the servo's own step in the grippers' coordinates
                return self._servo_drives(st, out, jac, gamma_hat, servo_targets)
            if jac.J_end is not None and (J_m := self.servo.measured_jacobian(end_rows(jac.J_end, self.arms))) is not None:
                if not finite(J_m):
                    out.fault = "non-finite measured Jacobian (the servo's probes and updates)"
                    return out
                law_jac = dataclasses.replace(jac, J=J_m, J_model=jac.model_J)  # eq. (2) on the object's measured response
        try:
            law, incs = self._law(st, law_jac, eps, grippers, gain, model, gamma_hat, plan, out)
        except np.linalg.LinAlgError as err:  # LAPACK's SVD gave up on a degenerate (finite) Jacobian
            out.fault = f"the law's pseudo-inverse failed ({err})"
            return out
        if not finite(law.step):
            out.fault = "non-finite shape step ΔΓ0 (Jacobian or law)"
            return out
        gamma_next = gamma_hat.perturbed(law.step)
        targets = self._targets(st, law_jac, gamma_hat, gamma_next, grippers, incs, model, plan)
        if self.response is not None:
            targets = self.response.dithered(targets, st.mean)
            out.response = self.response.status()
        if not finite(*(t.p for t in targets), *(t.R for t in targets)):
            out.fault = "non-finite gripper target"
            return out
        st.gamma_next = gamma_next
        st.targets_out = targets
        # the stability monitor reads the model's rigidity (its equilibrium's), also while eq. (2) steps
        # with the measured map
        st.last_sigma = law.sigma_min if law_jac is jac and jac.J_model is None else self._model_sigma(jac)
        st.gain_pinv_prev = law.gain_pinv
        st.cosines.predict((law_jac.J @ law.step).reshape(-1, 3))
        return out

    def _servo_drives(self, st: LoopState, out: StepResult, jac: JacobianResult, gamma_hat: Gamma0,
                      targets: list[Pose]) -> StepResult:
        """A cycle whose targets are the servo's (a probe pose, or its step in the grippers' coordinates):
        no model step is taken (nothing for the fold guard to count or an estimator to integrate: Γ0,k+1
        is Γ̂0 and no law gain is handed on); the stability monitor reads the model's rigidity."""
        assert self.servo is not None
        if not finite(*(t.p for t in targets), *(t.R for t in targets)):
            out.fault = "non-finite gripper target (the servo)"
            return out
        out.fold_h = fold_margin(jac, self.model.length)
        st.gamma_next, st.targets_out = gamma_hat, targets
        st.last_sigma = self._model_sigma(jac)
        st.gain_pinv_prev = None
        st.cosines.predict(self.servo.predicted.reshape(-1, 3))
        return out

    @staticmethod
    def _model_sigma(jac: JacobianResult) -> float:
        """σ_min of the model's own J's force/moment block (``jac.J_model`` when ``jac.J`` carries a
        correction or another map, else ``jac.J``), scaled as the law scales it (the number eq. (2)
        reports as ``LawStep.sigma_min`` on that Jacobian)."""
        s = force_moment_sigmas(jac.model_J * (jac.scale / jac.scale[0]), jac.mask)
        return float(s.min()) if s.size else float("nan")

    def _servo(self, st: LoopState, frame: Frame, grippers: list[Pose], eps: np.ndarray, gain: float,
               jac: JacobianResult, fresh: bool) -> list[Pose] | None:
        """The measured-response servo's targets this cycle (None: the model law's stand); its event
        (with, once a probe has measured the object's Jacobian, how far the model's map is from it)
        goes to the next record. ``fresh``: the estimator initialised this cycle (a re-estimation after
        the divergence guard or a retreat): the servo starts over. Without ``J_end`` (a Jacobian plugin
        that gives none) ``law=gamma`` cannot step and the servo stays in the model's mode."""
        servo = self.servo
        assert servo is not None
        if fresh or (jac.J_end is None and servo.c.law == ServoLaw.gamma):
            servo.reset()
            return None
        if servo.mode == MODEL and st.progress.waiting_for_ends:
            return None  # the markers have converged and the loop waits for the ends: no stall to probe
        probes = servo.probes
        was_probing = servo.mode == PROBE
        targets = servo.targets(st.clock.active, st.mean, grippers, frame.markers, eps, gain, fold_margin(jac, self.model.length))
        if was_probing and servo.mode == SERVO and servo.probes == probes:
            servo.compare(gripper_map(jac.model_J, jac, self.arms))  # may hand back to the model's law
            if servo.mode == MODEL:
                targets = None
        event = servo.event
        if event:
            st.pending_event = "; ".join(e for e in (st.pending_event, event) if e)
        return targets

    def prepare(self, st: LoopState, frame: Frame, grippers: list[Pose], wrenches: Any = None) -> bool:
        """Γ̂0 at t = 0 on the frame read before the loop starts (``frame``, world-frame markers [m];
        ``grippers`` world-frame poses and their ``wrenches`` [N, N m] read with it), and the Jacobian
        there, put in ``st`` as if a cycle -1 had estimated them: cycle 0 then refines Γ̂0 with one
        ordinary estimator ``update`` instead of running its t = 0 search (~0.5 s: many shooting
        solves) inside a real-time period. For real-time trials only: a simulated trial's cycle 0 reads
        its own frame and keeps its t = 0 search, so its results stay the same bit for bit.

        Returns False, leaving ``st`` unchanged, for an incomplete frame or a non-finite estimate (cycle
        0 then searches, as without this). Raises what the estimator or Jacobian raises."""
        if not frame.complete:
            return False
        st.wrenches = wrenches
        eps = (self.target - frame.markers).reshape(-1)
        gamma_hat, model = self._estimate(st, frame, grippers, eps)
        if not finite(gamma_hat.p0, gamma_hat.R0, gamma_hat.n0, gamma_hat.m0):
            return False
        plan, _ = self.plans_for(model)
        st.jac_prev = self._jacobian(model, gamma_hat, plan)
        st.gamma_hat = gamma_hat
        return True

    def _jacobian(self, model: Any, gamma_hat: Gamma0, plan: Any, shape_plan: Any = None) -> JacobianResult:
        """The Jacobian at the estimate, carrying the model-parameter directions the estimator asks for
        when both can (``contracts.SensitivityEstimator``); the next update reads them from it. That pass
        also gives the model's points of ``shape_plan`` (the trace's whole rod), saving an IVP."""
        if self._carries:
            directions = self.estimator.parameter_directions(model, gamma_hat)
            if directions is not None:
                return self.jacobian.compute_with(model, gamma_hat, plan, directions, shape=shape_plan)
        return self.jacobian.compute(model, gamma_hat, plan)

    def _estimate(self, st: LoopState, frame: Frame, grippers: list[Pose], eps: np.ndarray) -> tuple[Gamma0, Any]:
        """Γ̂0 (the estimator's initialize at the start or after a reset, else its update) and the model
        it holds for (an adapting estimator's adapted copy, else the configured one)."""
        data = EstimatorInput(frame, eps, grippers, st.gamma_hat, st.gamma_next,
                              None if st.gain_pinv_prev is None else st.gain_pinv_prev @ eps,
                              wrenches=None if st.wrenches is None else np.asarray(st.wrenches, dtype=float),
                              jacobian=st.jac_prev)
        gamma_hat = self.estimator.initialize(data) if st.gamma_hat is None else self.estimator.update(data)
        return gamma_hat, (self.estimator.model if self.adapting else self.model)

    def _law(self, st: LoopState, jac: JacobianResult, eps: np.ndarray, grippers: list[Pose], gain: float, model: Any,
             gamma_hat: Gamma0, plan: Any, out: StepResult) -> tuple[LawStep, list[tuple[np.ndarray, np.ndarray]] | None]:
        """Eq. (2)'s step ΔΓ0 with the null-space term, the fold guard (its margin into ``out``), a
        probing Jacobian's trust and the trust region; returns it and its grasped ends' linearised
        increments (None without J_end)."""
        c = self.c
        law = shape_step(jac, eps, gain, c.damping)
        if c.shape_gain > 0 and self.target_poses and jac.J_end is not None:
            # the whole shape: what the markers leave free brings the ends towards the target's end poses
            e_u = np.concatenate([np.concatenate([t.p - g.p, log_so3(t.R @ g.R.T)])
                                  for g, t in zip(grippers, self.target_poses, strict=True)])  # per arm, as grippers
            law = LawStep(law.step + null_space_step(jac, self.arms, e_u, gain * c.shape_gain), law.gain_pinv, law.sigmas)
        if st.guard is not None:
            guarded = st.guard.apply(law.step, jac, model, gamma_hat, plan)
            out.fold_h, out.fold_active, out.fold_barrier = guarded.margin, guarded.active, guarded.barrier
            if guarded.active:
                st.guard_cycles += 1
                st.barrier_cycles += guarded.barrier
                law = LawStep(guarded.step, law.gain_pinv, law.sigmas)
        else:
            out.fold_h = fold_margin(jac, model.length)
        if not jac.trust >= 1.0:  # the Jacobian asks for a probing step (ObservingJacobian); NaN: no step
            t = float(jac.trust) if jac.trust > 0.0 else 0.0
            law = LawStep(law.step * t, law.gain_pinv * t, law.sigmas)
        incs = self.end_increments(law.step, jac) if jac.J_end is not None else None
        if c.step_limit > 0 and incs is not None:
            law, factor = self.limit_step(law, incs)
            if factor != 1.0:
                incs = self.end_increments(law.step, jac)
        return law, incs

    def _targets(self, st: LoopState, jac: JacobianResult, gamma_hat: Gamma0, gamma_next: Gamma0, grippers: list[Pose],
                 incs: list[tuple[np.ndarray, np.ndarray]] | None, model: Any, plan: Any) -> list[Pose]:
        """The grippers' targets for Γ0,k+1 (``st.end_targets``, see ControllerConfig.end_targets)."""
        # Targets are the model's end-pose increments from Γ̂0 to Γ0,k+1 applied to the
        # measured grippers: when Γ̂0 sits exactly at the grippers (kinematic estimator)
        # this is the paper's absolute target; when the estimate follows the shape
        # (fit), a model-vs-reality offset of the ends never moves the arms.
        if st.end_targets == "absolute":
            # Algorithm 1 as written: the arms go to the end poses of the IVP of Γ0,k+1 (the paper's
            # [e_t, e_a]), not by increments from where they are
            _, pe, Re = positions_at(model, gamma_next, plan)
            absolute = self.grasped([Pose(gamma_next.p0, gamma_next.R0), Pose(pe, Re)])
            incs = [(t.p - g.p, log_so3(t.R @ g.R.T)) for g, t in zip(grippers, absolute, strict=True)]
        elif st.end_targets != "tangent" or incs is None:
            # the paper's: integrate Γ0,k+1 and take the chord to its end poses (with
            # "tangent", the linearised increments above: the two ends move in exactly the
            # ratio the Jacobian assumed, see ControllerConfig.end_targets)
            _, pe, Re = positions_at(model, gamma_next, plan)
            incs = self.grasped([(gamma_next.p0 - gamma_hat.p0, log_so3(gamma_next.R0 @ gamma_hat.R0.T)),
                                 (pe - jac.end_pose.p, log_so3(Re @ jac.end_pose.R.T))])
        return [Pose(g.p + dp, exp_so3(dr) @ g.R) for g, (dp, dr) in zip(grippers, incs, strict=False)]
