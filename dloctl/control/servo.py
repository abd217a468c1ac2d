"""The measured-response servo: when the model's law stops making progress near the target, measure
the object's Jacobian by probing and step with it (``controller.servo``).

The model law (eq. 2) steps with the model's Jacobian. On a cable whose structure the model does not
have (a stiffness profile off the estimator's pieces, anisotropy, a set curvature, a slip), that
Jacobian can point the step the wrong way: the error stalls or grows while the law predicts it falls
(docs/robustness.md). Near the target the object's response is nearly linear over a few millimetres,
and it can be *measured*: this module does that, in three modes.

* ``model``: the loop steps with the model's law. The servo watches the mean marker error: below
  ``engage_mm``, when the error has not fallen by ``min_progress`` of itself for ``window_s`` of
  active time (the model law converges far faster: a 20 mm error is at 1 mm in ~0.6 s at the
  default gain), it starts probing.
* ``probe``: the arms hold their poses u0 and then move each gripper coordinate in turn by +δ and
  −δ (``probe_m`` along the world axes, ``probe_rad`` about them), each for ``probe_cycles`` cycles
  of tracking; the measured gripper poses and markers at the end of each probe (and at u0) give, by
  least squares with an intercept, the map J_u from the grippers' motion to the markers' motion:
  the object's own Jacobian, whatever its structure. The arms return to u0 after every
  ``MeasuredServo.REVISIT`` probe poses and at the end, and the fit has a time column:
  y = ȳ + J_u (u − ū) + v (t − t̄), so an object that changes by itself while it is probed (a slip,
  creep) gives its drift v [m/s] to that column, not to J_u (the two samples of a ± pair, taken
  ``probe_cycles`` cycles apart, would otherwise read v Δt / 2δ as response). A drift above
  ``max_drift_mm_s`` discards the map (an object that changes by itself, a slip or creep, will not
  keep the map it had while probed): back to the model's law, whose estimator follows such a change,
  and the next probe waits twice as long. (A response that is not linear over ±δ also reads partly
  as drift, more with one arm, whose probe is half as long: measured with two arms only.)
* ``servo``: with ``law=gamma`` (default) the shape step takes eq. (2) with J = J_u G, G = ∂u/∂Γ0 the
  model's end map (:meth:`MeasuredServo.measured_jacobian`), so the law's scaling, fold guard and trust
  region apply; with ``law=gripper`` each cycle Δu = K J_u^† ε (damped pseudo-inverse, scaled
  coordinates) is applied to the measured grippers, at most ``step_m`` / ``step_rad`` per cycle. A
  Broyden rank-one update keeps J_u current from the loop's own motion (each time the grippers have
  moved ``update_m`` since the last update; a jump of more than 10 × that only re-anchors). A probe
  whose map agrees with the model's hands back to the model law (:meth:`MeasuredServo.compare`).
  Stalling again (the same progress test) probes again, at most ``max_probes`` times per trial; above
  ``leave_mm`` (also while probing: a probe that snapped the object) it hands back to the model law.

``probe_cycles`` counts the shape step's calls (every cycle without a settle gate or a hold).

Coordinates (world frame, SI): u stacks per arm (s = 0 first with two arms) the gripper position [m]
and the world-frame rotation vector of its orientation change [rad]; y stacks the markers [m]. In the
pseudo-inverse both are scaled dimensionless: positions by 1/L, rotations by 1 rad. The module is
pure numerics on poses and markers (no rod model): unit-tested on linear plants
(tests/test_servo.py).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from dloctl.contracts import Pose
from dloctl.control.linalg import damped_pinv
from dloctl.rod.so3 import exp_so3, log_so3

if TYPE_CHECKING:
    from dloctl.config import ServoConfig  # config and control are sibling layers: the type only

__all__ = ["MeasuredServo", "MODEL", "PROBE", "SERVO", "displacement"]

MODEL, PROBE, SERVO = "model", "probe", "servo"


def displacement(poses: list[Pose], ref: list[Pose]) -> np.ndarray:
    """u(poses) − u(ref): per arm (p − p_ref [m], log(R R_refᵀ) [rad], world frame), stacked."""
    return np.concatenate([np.concatenate([g.p - r.p, log_so3(g.R @ r.R.T)]) for g, r in zip(poses, ref, strict=True)])


def moved(poses: list[Pose], du: np.ndarray) -> list[Pose]:
    """``poses`` moved by ``du`` (the layout of :func:`displacement`)."""
    return [Pose(g.p + du[6 * i:6 * i + 3], exp_so3(du[6 * i + 3:6 * i + 6]) @ g.R) for i, g in enumerate(poses)]


class _Progress:
    """Has the mean error fallen by ``share`` of itself within ``window_s``? (reset at every such fall)"""

    def __init__(self, window_s: float, share: float) -> None:
        self.window_s, self.share = window_s, share
        self.ref_mm, self.ref_t = math.inf, math.nan

    def reset(self, mean_mm: float, t: float) -> None:
        self.ref_mm, self.ref_t = mean_mm, t

    def stalled(self, mean_mm: float, t: float) -> bool:
        if not math.isfinite(self.ref_t) or mean_mm <= (1.0 - self.share) * self.ref_mm:
            self.reset(mean_mm, t)
            return False
        return t - self.ref_t >= self.window_s


class MeasuredServo:
    """The three modes of the module docstring for one trial with ``arms`` arms and ``n_markers``
    markers on an object of length ``length`` [m]. The shape step calls :meth:`targets` once per
    updating cycle with a complete frame; it returns the grippers' targets (None: the model law's
    stand) and leaves what it did in :attr:`event` and :meth:`status`."""

    REVISIT = 8  # probe poses between two returns to u0 (each return is a sample for the time column)

    def __init__(self, config: ServoConfig, arms: int, n_markers: int, length: float) -> None:
        self.c = config
        self.arms, self.n_y, self.length = arms, 3 * n_markers, float(length)
        self.n_u = 6 * arms
        self.su = np.tile(np.array([self.length] * 3 + [1.0] * 3), arms)  # u's scales [m, rad]
        self.mode = MODEL
        self.J: np.ndarray | None = None  # measured J_u (n_y, n_u), physical units
        self.probes = 0
        self.updates = 0
        self.event = ""
        self.predicted = np.zeros(self.n_y)  # the marker motion [m] this cycle's step predicts
        self._progress = _Progress(config.window_s, config.min_progress)
        self._plan: list[np.ndarray] = []  # probe offsets still to visit (the last is back to u0)
        self._u0: list[Pose] = []
        self._samples: list[tuple[np.ndarray, np.ndarray, float]] = []  # (u − u0, y, t)
        self.drift_mm_s = math.nan  # |v| of the last fit: the markers' own motion while probed [mm/s]
        self._cycles = 0
        self._anchor: tuple[list[Pose], np.ndarray] | None = None
        self.model_disagreement = math.nan  # scaled |J_u,model − J_u| / |J_u| at the last probe (compare())
        self.handbacks = 0
        self._last = (math.nan, math.nan)  # (t [s], mean [mm]) of the last call

    def reset(self) -> None:
        """Back to the model's mode with nothing measured (a re-estimation: the object may have moved on
        another path than the grippers' since)."""
        self.mode, self.J, self._anchor, self._plan, self._samples = MODEL, None, None, [], []
        self._progress.reset(math.inf, math.nan)

    # ------------------------------------------------------------------ per cycle
    def targets(self, t: float, mean_mm: float, grippers: list[Pose], markers: np.ndarray, error: np.ndarray,
                gain: float, fold_h: float = math.inf) -> list[Pose] | None:
        """This cycle's targets: ``t`` active time [s], ``mean_mm`` the mean marker error [mm],
        ``grippers`` the measured poses, ``markers`` (n_c, 3) [m], ``error`` (3 n_c,) target − markers
        [m], ``gain`` the law's K, ``fold_h`` the model's fold margin (dloctl.control.fold; a probe
        starts only at ``min_fold_margin`` or more: next to a fold a probe can snap the object). None
        in ``model`` mode (the model law's targets stand)."""
        self.event = ""
        self.predicted = np.zeros(self.n_y)
        self._last = (t, mean_mm)
        y = np.asarray(markers, dtype=float).reshape(-1)
        near_fold = not fold_h >= self.c.min_fold_margin  # NaN (no J_end): no probe either
        if self.mode == MODEL:
            stalled = self._progress.stalled(mean_mm, t)  # fed every cycle: the window follows the error
            if stalled and mean_mm < self.c.engage_mm and self.probes < self.c.max_probes and not near_fold:
                self._start_probe(grippers, y, mean_mm)
            else:
                return None
        elif mean_mm > self.c.leave_mm:  # probing or stepping: too far for one linear map (a snap-through)
            what = "probing" if self.mode == PROBE else "stepping"
            self.reset()
            self._progress.reset(mean_mm, t)
            self.event = f"servo: mean error {mean_mm:.1f} mm above {self.c.leave_mm:g} mm while {what}, back to the model's law"
            return None
        elif self.mode == SERVO and self._progress.stalled(mean_mm, t) and self.probes < self.c.max_probes and not near_fold:
            self._start_probe(grippers, y, mean_mm)
        if self.mode == PROBE:
            out = self._probe_step(grippers, y, t)
            if out is not None:
                return out
            self._progress.reset(mean_mm, t)
            if self.mode == MODEL:  # the fit discarded a drifting object's map
                return None
        if self.c.law == "gamma":  # the caller steps eq. (2) with J_u G (measured_jacobian)
            self._broyden(grippers, y)
            return None
        return self._servo_step(grippers, y, error, gain)

    def measured_jacobian(self, G: np.ndarray) -> np.ndarray | None:
        """In ``servo`` mode with ``law=gamma``: J_u G (3 n_c, 12), the measured map from the grippers'
        motion to the markers' composed with the model's G = ∂u/∂Γ0 (6 arms, 12): the markers' Jacobian
        in Γ0 that eq. (2) steps with. None otherwise."""
        if self.mode != SERVO or self.c.law != "gamma" or self.J is None:
            return None
        return self.J @ G

    # ------------------------------------------------------------------ probing
    def _start_probe(self, grippers: list[Pose], y: np.ndarray, mean_mm: float) -> None:
        self.mode = PROBE
        self.probes += 1
        self._u0 = list(grippers)
        self._samples = [(np.zeros(self.n_u), y.copy(), float(self._last[0]))]
        plan: list[np.ndarray] = []
        moves = 0
        for i in range(self.n_u):
            d = np.zeros(self.n_u)
            d[i] = self.c.probe_m if i % 6 < 3 else self.c.probe_rad
            for pose in (d, -d):
                plan.append(pose)
                moves += 1
                if moves % self.REVISIT == 0 and moves < 2 * self.n_u:
                    plan.append(np.zeros(self.n_u))  # back at u0 for a sample: the time column's support
        self._plan = [*plan, np.zeros(self.n_u)]
        self._cycles = 0
        self.event = (f"servo: no progress at {mean_mm:.2f} mm; probing the object's response ({moves} motions of "
                      f"{self.c.probe_m * 1e3:g} mm / {self.c.probe_rad:g} rad), round {self.probes}")

    def _probe_step(self, grippers: list[Pose], y: np.ndarray, t: float) -> list[Pose] | None:
        """The current probe pose (tracked ``probe_cycles`` cycles, then measured); None once the
        probes are done and J_u was fitted (the arms are back at u0)."""
        self._cycles += 1
        if self._cycles > self.c.probe_cycles:
            self._cycles = 1
            done = self._plan.pop(0)
            self._samples.append((displacement(grippers, self._u0), y.copy(), float(t)))  # a pose reached (u0 too)
            if not self._plan:  # back at u0 (the plan's last entry): fit
                assert not np.any(done)
                self._fit()
                return None
        return moved(self._u0, self._plan[0])

    def _fit(self) -> None:
        """J_u by least squares with an intercept and a time column on the probe samples:
        y − ȳ = J_u (u − ū) + v (t − t̄)."""
        U = np.array([s[0] for s in self._samples])
        Y = np.array([s[1] for s in self._samples])
        T = np.array([s[2] for s in self._samples])
        Uc, Yc, Tc = U - U.mean(axis=0), Y - Y.mean(axis=0), T - T.mean()
        # (dropping the directions below a noise floor estimated from the fit's residual was tried: the
        # residual holds the response's nonlinearity and the object's change during the probes, the floor
        # came out at 1-4 of 12 directions kept, and the heterogeneous battery lost 3 of 10 trials)
        # (the samples' times differ: each pose is tracked probe_cycles >= 1 cycles of active time)
        sol, *_ = np.linalg.lstsq(np.column_stack([Uc / self.su, Tc]), Yc, rcond=None)
        self.J, v = sol[: self.n_u].T / self.su, sol[self.n_u]
        speeds = np.linalg.norm(v.reshape(-1, 3), axis=1)  # each marker's own drift [m/s]
        self.drift_mm_s = float(np.sqrt(np.mean(speeds**2))) * 1e3  # rms over the markers
        self.mode = SERVO
        self._anchor = None
        if self.drift_mm_s > self.c.max_drift_mm_s:  # the object changes by itself: its map will not hold
            self.J = None
            self.event = (f"servo: the markers drifted {self.drift_mm_s:.2f} mm/s by themselves while probed (above "
                          f"{self.c.max_drift_mm_s:g}): the object is changing, map discarded")
            self._hand_back()
            return
        s = np.linalg.svd(self._scaled(self.J), compute_uv=False)
        self.event = (f"servo: measured the object's Jacobian from {len(self._samples)} poses (scaled singular values "
                      f"{s[0]:.3g} … {s[-1]:.3g}; the markers' own drift {self.drift_mm_s:.2f} mm/s); stepping with it")

    def compare(self, J_model: np.ndarray | None) -> None:
        """Right after a probe: the model's map ``J_model`` (3 n_c, 6 arms; physical units, None at a
        fold) against the measured one. Within ``agree_below`` (relative Frobenius distance) the stall
        was not the model's Jacobian: back to the model's law, and the next probe waits twice as long
        for progress (each hand-back doubles the window)."""
        if self.J is None or J_model is None:
            return
        Jm, Js = self._scaled(J_model), self._scaled(self.J)  # dimensionless: independent of the length
        rel = float(np.linalg.norm(Jm - Js) / max(float(np.linalg.norm(Js)), 1e-300))
        cos = float(np.sum(Jm * Js) / max(float(np.linalg.norm(Jm) * np.linalg.norm(Js)), 1e-300))
        self.model_disagreement = rel
        self.event += f" (the model's map differs by {rel:.0%}, cosine {cos:.2f})"
        if rel < self.c.agree_below:
            self.event += "; it agrees with the measured one"
            self._hand_back()

    def _hand_back(self) -> None:
        """Back to the model's law after a probe; the next probe waits twice as long for progress (each
        hand-back doubles the window). Says so at the end of :attr:`event`."""
        self.mode = MODEL
        self.handbacks += 1
        self._progress.window_s = self.c.window_s * 2.0 ** self.handbacks
        self._progress.reset(self._last[1], self._last[0])
        more = (f"next probe after {self._progress.window_s:g} s without progress" if self.probes < self.c.max_probes
                else f"no more probes ({self.c.max_probes} done)")
        self.event += f"; back to the model's law ({more})"

    # ------------------------------------------------------------------ stepping
    def _scaled(self, J: np.ndarray) -> np.ndarray:
        return J * self.su / self.length

    def _servo_step(self, grippers: list[Pose], y: np.ndarray, error: np.ndarray, gain: float) -> list[Pose]:
        assert self.J is not None
        self._broyden(grippers, y)
        A = self._scaled(self.J)
        sigma_max = float(np.linalg.norm(A, 2)) if A.size else 1.0
        pinv, _ = damped_pinv(A, self.c.damping * sigma_max)  # the project's damped pseudo-inverse, damping relative to σ_max
        du_s = gain * (pinv @ (error / self.length))
        du = du_s * self.su
        du *= self._limit(du)
        self.predicted = self.J @ du
        return moved(grippers, du)

    def _limit(self, du: np.ndarray) -> float:
        """The factor (≤ 1) that keeps every arm's step within ``step_m`` and ``step_rad``."""
        f = 1.0
        for i in range(self.arms):
            t, r = float(np.linalg.norm(du[6 * i:6 * i + 3])), float(np.linalg.norm(du[6 * i + 3:6 * i + 6]))
            f = min(f, self.c.step_m / max(t, 1e-300), self.c.step_rad / max(r, 1e-300))
        return f

    def _broyden(self, grippers: list[Pose], y: np.ndarray) -> None:
        """J_u += (Δy − J_u Δu) Δuᵀ / |Δu|² (scaled) once the grippers moved ``update_m`` since the last update."""
        assert self.J is not None
        if self._anchor is None:
            self._anchor = (list(grippers), y.copy())
            return
        du = displacement(grippers, self._anchor[0])
        du_s = du / self.su
        motion = float(np.linalg.norm(du_s)) * self.length
        if motion < self.c.update_m:
            return
        if motion > 10.0 * self.c.update_m:  # not one small step (a hold, a jump): re-anchor, learn nothing
            self._anchor = (list(grippers), y.copy())
            return
        dy = y - self._anchor[1]
        n2 = float(du_s @ du_s)
        self.J = self.J + np.outer(dy - self.J @ du, du_s / self.su) / n2
        self._anchor = (list(grippers), y.copy())
        self.updates += 1
