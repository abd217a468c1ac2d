"""The safety supervisor between the law and every robot plugin.

It clips speeds and accelerations, keeps grippers in the workspace box and never lets them separate
beyond L (1 - margin) (a real cable must not be stretched), and decides when the loop must stop:
σ_min of the stability monitor below threshold, perception stale beyond a timeout, a gripper outside
the box. Commands only ever get smaller here; nothing upstream (UI included) can bypass it.

It trusts nothing it is given: its own limits are checked when it is built (:class:`ConfigError`), and
a non-finite or mis-shaped twist, gripper pose or period makes :meth:`Supervisor.filter` return zero
twists with a ``stop_reason`` instead of passing anything through. NaN is refused before any limit is
computed (``n > vmax`` is False for NaN), norms are taken with ``math.hypot`` (no overflow for huge
finite values), and the output is checked against every speed, workspace and separation limit once
more before it leaves, with comparisons NaN would fail (:meth:`Supervisor.filter`, last step).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from typing import TYPE_CHECKING, Any

import numpy as np

from dloctl.contracts import Pose
from dloctl.errors import ConfigError

if TYPE_CHECKING:
    from dloctl.config import SafetyConfig

__all__ = ["Supervisor", "Verdict", "WALL_HORIZON_S", "NOTE_ACCEL", "NOTE_WALL", "NOTE_SEPARATION", "NOTE_RECHECK"]

WALL_HORIZON_S = 0.1  # approach time constant near the workspace walls [s]

# Notes the filter writes when a limit changed the command (tests and the trace read them).
NOTE_ACCEL = "acceleration limited"
NOTE_WALL = "near workspace bound"
NOTE_SEPARATION = "separation limited"
NOTE_RECHECK = "rescaled by the final check"

# Shrink steps for the final check when the factor it computed misses a limit by round-off (a few ulps);
# 0 always passes (a zero command keeps every gripper where it is), so the search ends.
_ZERO3 = [0.0, 0.0, 0.0]  # the clamped end's velocity [m/s] (read only)
_SHRINK = (1.0, 1.0 - 1e-12, 1.0 - 1e-9, 1.0 - 1e-6, 0.999, 0.9, 0.5, 0.1, 0.0)


@dataclass
class Verdict:
    """What the supervisor lets through for one period.

    Attributes:
        twists: (n_arms, 6) twists [v (m/s), ω (rad/s)], world frame; all zero with a ``stop_reason``.
        stop_reason: non-empty when the input could not be made safe (non-finite, mis-shaped): stop the arms.
        notes: which limits changed the command, "; "-separated.
        speed_scale: common factor in [0, 1] the speed limits (step 2 of :meth:`Supervisor.filter`) applied to
            the commanded twists; 0 on a stop. A rescale by the final check is reported in ``notes``.
    """

    twists: np.ndarray
    stop_reason: str = ""
    notes: str = ""
    speed_scale: float = 1.0


def _hyp(v: Sequence[float] | np.ndarray) -> float:
    """Euclidean norm of a 3-vector without overflow (math.hypot scales; |v| of 1e200 stays finite)."""
    return math.hypot(v[0], v[1], v[2])


def _fmt(x: Any) -> str:
    return repr(float(x)) if isinstance(x, (int, float, np.floating, np.integer)) and not isinstance(x, bool) else repr(x)


def _check_number(key: str, value: Any, lo: float, lo_open: bool, hi: float | None, unit: str = "") -> float:
    """``value`` as a float, or ConfigError naming ``key``, the value and the valid range."""
    rng = (f"> {lo:g}" if lo_open else f">= {lo:g}") if hi is None else f"in {'(' if lo_open else '['}{lo:g}, {hi:g})"
    what = f"a finite number {rng}" + (f" [{unit}]" if unit else "")
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    x = float(value) if ok else math.nan
    if not (math.isfinite(x) and (x > lo if lo_open else x >= lo) and (hi is None or x < hi)):
        raise ConfigError(f"{key} must be {what}, got {_fmt(value)}")
    return x


def _check_vector3(key: str, value: Any, unit: str) -> np.ndarray:
    try:
        items = list(value)
    except TypeError:
        raise ConfigError(f"{key} must be a list of 3 finite numbers [{unit}], got {value!r}") from None
    if len(items) != 3:
        raise ConfigError(f"{key} must be a list of 3 finite numbers [{unit}], got {len(items)} elements: {items!r}")
    for a, x in enumerate(items):
        ok = isinstance(x, (int, float, np.floating, np.integer)) and not isinstance(x, bool)
        if not (ok and math.isfinite(float(x))):
            raise ConfigError(f"{key}[{a}] must be a finite number [{unit}], got {_fmt(x)}")
    return np.array([float(x) for x in items])


def _pose_position(pose: Any) -> tuple[str, str, list[float]]:
    """('', '', p as 3 floats [m]) if ``pose`` has a finite p (3,) and R (3, 3), else
    ('non-finite' or 'invalid', what is wrong, [])."""
    try:
        p = np.asarray(pose.p, dtype=float)
        R = np.asarray(pose.R, dtype=float)
    except (AttributeError, TypeError, ValueError):
        return "invalid", "not a pose with numeric p and R", []
    if p.shape != (3,) or R.shape != (3, 3):
        return "invalid", f"shapes p {p.shape}, R {R.shape} (expected (3,) and (3, 3))", []
    position: list[float] = p.tolist()
    if not all(map(math.isfinite, position)):
        return "non-finite", f"p {position}", []
    if not all(map(math.isfinite, R.ravel().tolist())):
        return "non-finite", f"R {R.tolist()}", []
    return "", "", position


def _pose_problem(pose: Any) -> tuple[str, str]:
    """('', '') if ``pose`` has a finite p (3,) and R (3, 3), else ('non-finite' or 'invalid', what is wrong)."""
    kind, detail, _ = _pose_position(pose)
    return kind, detail


def _gripper_positions(grippers: Any, arms: int) -> tuple[str, list[list[float]]]:
    """('', the grippers' positions as rows of 3 floats [m, world frame]) if ``grippers`` is one finite
    pose per arm, else (the stop reason, [])."""
    try:
        n = len(grippers)
    except TypeError:
        return f"gripper poses are not a list of {arms} poses: {grippers!r}", []
    if n != arms:
        return f"expected {arms} gripper poses, got {n}", []
    positions = []
    for i, g in enumerate(grippers):
        kind, detail, p = _pose_position(g)
        if kind:
            return f"{kind} gripper {i} pose: {detail}", []
        positions.append(p)
    return "", positions


class Supervisor:
    """Limits every commanded twist and decides when the loop must stop.

    Args:
        cfg: the limits (see :class:`~dloctl.config.SafetyConfig`); checked here, whoever built them.
        length: cable length L [m]; grippers never farther apart than L (1 - separation_margin).
        arms: 2 (both ends held) or 1 (s = 0 clamped at ``base``).
        base: pose of the clamped end (world frame) with one arm; ignored with two.

    Raises:
        ConfigError: a limit is non-finite or out of range, the box is not 3 + 3 numbers with min < max,
            the length is not finite and positive, or one arm has no finite base pose.
    """

    def __init__(self, cfg: SafetyConfig, length: float, arms: int, base: Pose | None) -> None:
        k = "controller.safety."
        self.max_speed = _check_number(k + "max_speed_m_s", cfg.max_speed_m_s, 0.0, True, None, "m/s")
        self.max_angular_speed = _check_number(k + "max_angular_speed_rad_s", cfg.max_angular_speed_rad_s, 0.0, True, None, "rad/s")
        self.max_accel = _check_number(k + "max_accel_m_s2", cfg.max_accel_m_s2, 0.0, True, None, "m/s^2")
        self.max_angular_accel = _check_number(k + "max_angular_accel_rad_s2", cfg.max_angular_accel_rad_s2, 0.0, True, None, "rad/s^2")
        self.lo = _check_vector3(k + "workspace_min", cfg.workspace_min, "m")
        self.hi = _check_vector3(k + "workspace_max", cfg.workspace_max, "m")
        for a in range(3):
            if not self.lo[a] < self.hi[a]:
                raise ConfigError(f"{k}workspace_min[{a}] must be < {k}workspace_max[{a}] = {float(self.hi[a])!r}, got {float(self.lo[a])!r}")
        margin = _check_number(k + "separation_margin", cfg.separation_margin, 0.0, False, 1.0)
        self.sigma_threshold = _check_number(k + "sigma_min", cfg.sigma_min, 0.0, False, None)
        self.stale_timeout = _check_number(k + "stale_timeout_s", cfg.stale_timeout_s, 0.0, True, None, "s")
        self.length = _check_number("object.length", length, 0.0, True, None, "m")
        if isinstance(arms, bool) or arms not in (1, 2):
            raise ConfigError(f"arms must be 1 or 2, got {arms!r}")
        if arms == 1:
            if base is None:
                raise ConfigError("task.base_pose must be given with one arm (the clamped end), got None")
            kind, detail = _pose_problem(base)
            if kind:
                raise ConfigError(f"task.base_pose must be a finite pose (p (3,) [m], R (3, 3)), got a {kind} one: {detail}")
        self.cfg = cfg
        self.arms = int(arms)
        self.base = base
        self.max_separation = self.length * (1.0 - margin)
        self._lo, self._hi = self.lo.tolist(), self.hi.tolist()
        self._lo_inside = [x - 1e-9 for x in self._lo]  # the box with the round-off stop_check allows [m]
        self._hi_inside = [x + 1e-9 for x in self._hi]
        self._base_p: list[float] = np.asarray(base.p, dtype=float).tolist() if arms == 1 and base is not None else []
        self._last: list[list[float]] = [[0.0] * 6 for _ in range(self.arms)]  # previous output (accel reference)
        self.wall_horizon_s = WALL_HORIZON_S

    # ------------------------------------------------------------------------------------------ stop
    def stop_check(self, sigma_min: float, stale_s: float, grippers: list[Pose]) -> str:
        """A reason to stop now, or ''.

        In this order:

        - a gripper pose that is not finite p (3,) and R (3, 3), or not one pose per arm: stop;
        - ``stale_s`` [s] (age of the newest perception frame) NaN or ±inf: stop;
        - ``sigma_min`` (scaled smallest singular value of the stability monitor): NaN means "no stability
          estimate yet" (no Jacobian so far) and is not a stop; ±inf or a negative value cannot be a
          singular value and is a stop; a finite value below the threshold is the stability stop;
        - ``stale_s`` above the timeout (exactly at it is not stale yet);
        - a gripper outside the workspace box (1e-9 m of round-off allowed).
        """
        problem, ps = _gripper_positions(grippers, self.arms)
        if problem:
            return problem
        try:
            stale = float(stale_s)
            sigma = float(sigma_min)
        except (TypeError, ValueError):
            return f"stale_s {stale_s!r} or sigma_min {sigma_min!r} is not a number"
        if not math.isfinite(stale):
            return f"non-finite perception staleness {stale} s (timeout {self.stale_timeout:.2f} s)"
        if math.isinf(sigma) or sigma < 0:
            return f"stability: sigma_min {sigma:.3g} is not a valid estimate (a singular value is finite and >= 0)"
        if sigma < self.sigma_threshold:  # False for NaN: no estimate yet
            return f"stability: sigma_min {sigma:.3g} below threshold {self.sigma_threshold:.3g}"
        if stale > self.stale_timeout:
            return f"perception stale for {stale:.2f} s (timeout {self.stale_timeout:.2f} s)"
        lo, hi = self._lo_inside, self._hi_inside
        for i, p in enumerate(ps):
            if p[0] < lo[0] or p[1] < lo[1] or p[2] < lo[2] or p[0] > hi[0] or p[1] > hi[1] or p[2] > hi[2]:
                return f"gripper {i} at {np.round(np.array(p), 3).tolist()} is outside the workspace box"
        return ""

    # ---------------------------------------------------------------------------------------- filter
    def _input_problem(self, twists: Any, grippers: list[Pose], dt_s: Any) -> tuple[str, list[list[float]], list[list[float]]]:
        """('', twists as rows of floats, gripper positions as rows of floats [m]) if the input is usable,
        else (the stop reason, [], [])."""
        ok = isinstance(dt_s, (int, float, np.floating, np.integer)) and not isinstance(dt_s, bool)
        if not (ok and math.isfinite(float(dt_s)) and float(dt_s) > 0):
            return f"non-finite or non-positive period dt_s {_fmt(dt_s)} (must be a finite number > 0 [s])", [], []
        try:
            tw = np.asarray(twists, dtype=float)
        except (TypeError, ValueError):
            return "commanded twists are not numeric", [], []
        if tw.shape != (self.arms, 6):
            return f"commanded twists have shape {tw.shape}, expected {(self.arms, 6)}", [], []
        rows: list[list[float]] = tw.tolist()
        bad = [f"non-finite commanded twist for arm {i}: {row}" for i, row in enumerate(rows) if not all(map(math.isfinite, row))]
        if bad:
            return "; ".join(bad), [], []
        problem, ps = _gripper_positions(grippers, self.arms)
        return (problem, [], []) if problem else ("", rows, ps)

    def _ends(self, out: list[list[float]], ps: list[list[float]]) -> tuple[list[float], list[float], list[float], list[float]]:
        """(p_a, p_b, v_a, v_b) [m, m/s]: the two ends whose distance is limited (the clamp for one arm)."""
        if self.arms == 2:
            return ps[0], ps[1], out[0][:3], out[1][:3]
        return self._base_p, ps[-1], _ZERO3, out[-1][:3]

    def _violates(self, out: list[list[float]], ps: list[list[float]], dt: float) -> bool:
        """True if ``out`` breaks a speed, workspace or separation limit (NaN breaks every one).

        The expressions are the ones a reader would write (|v| by math.hypot, next position p + v dt,
        next distance |(p_b + v_b dt) - (p_a + v_a dt)|), so what passes here passes there bit for bit.
        """
        hmax = max(self.wall_horizon_s, dt)
        vmax, wmax = self.max_speed, self.max_angular_speed
        los, his = self._lo, self._hi
        for row, p in zip(out, ps, strict=True):
            if not (math.hypot(row[0], row[1], row[2]) <= vmax and math.hypot(row[3], row[4], row[5]) <= wmax):
                return True
            for a in (0, 1, 2):  # (w if w > 0.0 else 0.0) is max(0.0, w) for every float, NaN and -0.0 included
                v, x = row[a], p[a]
                if v > 0:
                    room = his[a] - x
                    if not (v <= (room if room > 0.0 else 0.0) / hmax and (x > his[a] or x + v * dt <= his[a])):
                        return True
                elif v < 0:
                    room = x - los[a]
                    if not (-v <= (room if room > 0.0 else 0.0) / hmax and (x < los[a] or x + v * dt >= los[a])):
                        return True
        pa, pb, va, vb = self._ends(out, ps)
        dist = math.hypot(pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2])
        nxt = math.hypot((pb[0] + vb[0] * dt) - (pa[0] + va[0] * dt), (pb[1] + vb[1] * dt) - (pa[1] + va[1] * dt),
                         (pb[2] + vb[2] * dt) - (pa[2] + va[2] * dt))
        return not nxt <= max(self.max_separation, dist)

    def _safe_factor(self, out: list[list[float]], ps: list[list[float]], dt: float) -> float:
        """Largest common factor f in [0, 1] for which f ``out`` keeps every speed, workspace and
        separation limit in exact arithmetic (the caller checks it in floating point)."""
        f = 1.0
        hmax = max(self.wall_horizon_s, dt)
        for row, p in zip(out, ps, strict=True):
            for n, vmax in ((_hyp(row[:3]), self.max_speed), (_hyp(row[3:]), self.max_angular_speed)):
                if n > vmax:
                    f = min(f, vmax / n)
            for lo, hi, x, v in zip(self._lo, self._hi, p, row[:3], strict=False):
                cap = max(0.0, hi - x if v > 0 else x - lo) / hmax
                if abs(v) > cap:
                    f = min(f, cap / abs(v))
        # separation: |d + f r| <= R with d = p_b - p_a, r = (v_b - v_a) dt, R = max(limit, |d|). The
        # distance is convex in f and within R at f = 0, so the valid f form an interval [0, f*].
        pa, pb, va, vb = self._ends(out, ps)
        d = [b - a for a, b in zip(pa, pb, strict=True)]
        r = [(wb - wa) * dt for wa, wb in zip(va, vb, strict=True)]
        dist = _hyp(d)
        R = max(self.max_separation, dist)
        if _hyp([x + y for x, y in zip(d, r, strict=True)]) > R:
            a2 = sum(x * x for x in r)
            b = sum(x * y for x, y in zip(d, r, strict=True))
            disc = b * b - a2 * (dist * dist - R * R)
            root = (-b + math.sqrt(disc)) / a2 if a2 > 0 and math.isfinite(disc) and disc >= 0 else 0.0
            f = min(f, max(0.0, root))
        return f

    def _limit_speed(self, out: list[list[float]], notes: list[str]) -> tuple[list[list[float]], float]:
        """Step 2: (the twists scaled by one common factor within both speed limits, that factor)."""
        factor = 1.0
        vmax, wmax = self.max_speed, self.max_angular_speed
        for row in out:  # math.hypot cannot overflow, and NaN was refused before
            n = math.hypot(row[0], row[1], row[2])
            if n > vmax:
                factor = min(factor, vmax / n)
            n = math.hypot(row[3], row[4], row[5])
            if n > wmax:
                factor = min(factor, wmax / n)
        if factor < 1.0:
            out = [[x * factor for x in row] for row in out]
            notes.append(f"speed limited x{factor:.3g}")
        return out, factor

    def _limit_accel(self, out: list[list[float]], dt: float, notes: list[str]) -> list[list[float]]:
        """Step 3: the largest blend t with last + t (out - last) within both acceleration limits."""
        t = 1.0
        last = self._last
        for row, prev in zip(out, last, strict=True):
            for k, amax in ((0, self.max_accel), (3, self.max_angular_accel)):
                dv = math.hypot(row[k] - prev[k], row[k + 1] - prev[k + 1], row[k + 2] - prev[k + 2])
                if dv > amax * dt:
                    t = min(t, amax * dt / dv)
        if t < 1.0:
            out = [[y + t * (x - y) for x, y in zip(row, prev, strict=True)] for row, prev in zip(out, last, strict=True)]
            notes.append(f"{NOTE_ACCEL} x{t:.3g}")
        return out

    def _limit_walls(self, out: list[list[float]], ps: list[list[float]], dt: float, notes: list[str]) -> None:
        """Step 4, in place: the speed towards a wall at most (distance to it) / max(wall horizon, dt)."""
        hmax = max(self.wall_horizon_s, dt)
        los, his = self._lo, self._hi
        for i, (row, p) in enumerate(zip(out, ps, strict=True)):
            capped = False
            for a in (0, 1, 2):
                v = row[a]
                room = (his[a] - p[a]) if v > 0 else (p[a] - los[a])
                cap = (room if room > 0.0 else 0.0) / hmax  # max(0.0, room), as in _violates
                if abs(v) > cap:
                    row[a] = math.copysign(cap, v)
                    capped = True
            if capped:
                notes.append(f"gripper {i} {NOTE_WALL}")

    def _limit_separation(self, out: list[list[float]], ps: list[list[float]], dt: float, notes: list[str]) -> None:
        """Step 5, in place: the relative velocity along the ends' axis is chosen so that
        (d + v_u dt)^2 + |v_perp dt|^2 <= goal^2 (the perpendicular part scaled down if it alone would
        exceed it); beyond the limit the ends close in, at most at max speed."""
        pa, pb, va, vb = self._ends(out, ps)
        d_list = [pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]]
        rel_list = [(vb[0] - va[0]) * dt, (vb[1] - va[1]) * dt, (vb[2] - va[2]) * dt]
        dist = math.hypot(d_list[0], d_list[1], d_list[2])
        smax = self.max_separation
        if not (dist > 0 and math.hypot(d_list[0] + rel_list[0], d_list[1] + rel_list[1], d_list[2] + rel_list[2]) > smax + 1e-15):
            return
        d, rel = np.array(d_list), np.array(rel_list)
        u = d / dist
        along = float(rel @ u)
        perp = rel - along * u
        goal = dist if dist <= smax else max(smax, dist - self.max_speed * dt)
        pn = _hyp(perp)
        if pn > goal:
            perp *= goal / pn * (1 - 1e-9)
            pn = _hyp(perp)
        new_along = min(along, math.sqrt(max(goal * goal - pn * pn, 0.0)) - dist)
        corr_v = (((along - new_along) * u + (rel - along * u - perp)) / dt).tolist()
        if self.arms == 2:
            out[0][:3] = [x + 0.5 * c for x, c in zip(out[0][:3], corr_v, strict=True)]
            out[1][:3] = [x - 0.5 * c for x, c in zip(out[1][:3], corr_v, strict=True)]
        else:
            out[-1][:3] = [x - c for x, c in zip(out[-1][:3], corr_v, strict=True)]
        notes.append(f"{NOTE_SEPARATION} to {smax:.3f} m")

    def _final_check(self, out: list[list[float]], ps: list[list[float]], dt: float, notes: list[str]) -> list[list[float]]:
        """Step 6: ``out`` if it keeps every speed, workspace and separation limit, else ``out`` scaled by
        the largest common factor that does (0 always does)."""
        if not all(map(math.isfinite, chain.from_iterable(out))):
            notes.append(f"{NOTE_RECHECK} x0 (non-finite intermediate)")
            return [[0.0] * 6 for _ in range(self.arms)]  # only from overflowing limits (~1e308); zero keeps every limit
        if not self._violates(out, ps, dt):
            return out
        f0 = self._safe_factor(out, ps, dt)
        for s in _SHRINK:
            cand = [[x * (f0 * s) for x in row] for row in out]
            if not self._violates(cand, ps, dt):
                break
        notes.append(f"{NOTE_RECHECK} x{f0 * s:.3g}")
        return cand

    def filter(self, twists: np.ndarray, grippers: list[Pose], dt_s: float) -> Verdict:
        """Limit ``twists`` (n_arms, 6) [v m/s, ω rad/s, world frame] for one period ``dt_s`` [s].

        ``grippers`` are the measured gripper poses (world frame). In this order:

        1. Input: a non-finite or mis-shaped twist or gripper pose, or ``dt_s`` not finite and > 0, gives
           zero twists and a ``stop_reason`` naming what was wrong (never a pass-through); the
           acceleration reference is reset to rest (the arms are to be stopped).
        2. Speed: all arms' twists scaled by one common factor so every |v| <= max_speed and
           |ω| <= max_angular_speed; the commanded direction is kept (per-axis clipping would bend it).
        3. Acceleration: blended from the previous output by one common factor so that every
           |Δv| <= max_accel dt and |Δω| <= max_angular_accel dt.
        4. Workspace: the speed towards a wall is at most (distance to it) / max(wall horizon, dt), so a
           gripper inside the box slows down smoothly and never leaves it within one period.
        5. Separation: the next distance between the held ends (positions + v dt) never exceeds
           max(L (1 - margin), current distance); beyond the limit the ends close in.
        6. Final check: steps 4 and 5 change single components and may add velocity, so the result is
           checked against every speed, workspace and separation limit again and, if one is missed,
           scaled by the largest common factor that keeps them all (0 always does).

        Steps 4 to 6 may change the velocity by more than the acceleration limit in one period (a
        gripper reported at a wall while moving towards it): the position limits win, because a
        crossed wall or a stretched cable is damage, while a hard deceleration is only the robot's own
        acceleration limits to smooth. The speed limits always hold.

        The steps are plain Python over the rows' floats (no numpy on the common path: the call overhead
        of numpy on 3-vectors was most of the supervisor's time), with the same operations in the same
        order as the array form, so the results are bit for bit those of the array form.
        """
        problem, out, ps = self._input_problem(twists, grippers, dt_s)
        if problem:
            self._last = [[0.0] * 6 for _ in range(self.arms)]
            return Verdict(np.zeros((self.arms, 6)), stop_reason=problem, notes=problem, speed_scale=0.0)
        dt = float(dt_s)
        notes: list[str] = []
        out, factor = self._limit_speed(out, notes)
        out = self._limit_accel(out, dt, notes)
        self._limit_walls(out, ps, dt, notes)
        self._limit_separation(out, ps, dt, notes)
        out = self._final_check(out, ps, dt, notes)
        self._last = out
        return Verdict(np.array(out), notes="; ".join(notes), speed_scale=factor)

    def hold(self) -> np.ndarray:
        """Zero twists (a held cycle); the acceleration limit is the robot's to honour."""
        self._last = [[0.0] * 6 for _ in range(self.arms)]
        return np.zeros((self.arms, 6))
