"""The safety supervisor between the law and every robot plugin.

It clips speeds and accelerations, keeps grippers in the workspace box and never lets them separate
beyond L (1 - margin) (a real cable must not be stretched), and decides when the loop must stop:
σ_min of the stability monitor below threshold, perception stale beyond a timeout, a gripper outside
the box. Commands only ever get smaller here; nothing upstream (UI included) can bypass it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dloctl.config import SafetyConfig
from dloctl.contracts import Pose

__all__ = ["Supervisor", "Verdict"]


@dataclass
class Verdict:
    twists: np.ndarray
    stop_reason: str = ""
    notes: str = ""
    speed_scale: float = 1.0


class Supervisor:
    def __init__(self, cfg: SafetyConfig, length: float, arms: int, base: Pose | None) -> None:
        self.cfg = cfg
        self.length = length
        self.arms = arms
        self.base = base
        self.lo = np.asarray(cfg.workspace_min, dtype=float)
        self.hi = np.asarray(cfg.workspace_max, dtype=float)
        self.max_separation = length * (1.0 - cfg.separation_margin)
        self._last = np.zeros((arms, 6))
        self.wall_horizon_s = 0.1  # approach time constant near the workspace walls [s]

    def stop_check(self, sigma_min: float, stale_s: float, grippers: list[Pose]) -> str:
        """A reason to stop now, or ''."""
        c = self.cfg
        if np.isfinite(sigma_min) and sigma_min < c.sigma_min:
            return f"stability: sigma_min {sigma_min:.3g} below threshold {c.sigma_min:.3g}"
        if stale_s > c.stale_timeout_s:
            return f"perception stale for {stale_s:.2f} s (timeout {c.stale_timeout_s:.2f} s)"
        for i, g in enumerate(grippers):
            if np.any(g.p < self.lo - 1e-9) or np.any(g.p > self.hi + 1e-9):
                return f"gripper {i} at {np.round(g.p, 3).tolist()} is outside the workspace box"
        return ""

    def filter(self, twists: np.ndarray, grippers: list[Pose], dt_s: float) -> Verdict:
        """Limit ``twists`` (n_arms, 6) for one period ``dt_s``."""
        c = self.cfg
        out = np.array(twists, dtype=float, copy=True)
        notes = []
        # Speed and acceleration limits scale all arms' twists by one common factor, so the commanded
        # motion keeps the direction the law asked for (per-axis clipping would bend it).
        factor = 1.0
        for i in range(self.arms):
            for sl, vmax in ((slice(0, 3), c.max_speed_m_s), (slice(3, 6), c.max_angular_speed_rad_s)):
                n = float(np.linalg.norm(out[i, sl]))
                if n > vmax:
                    factor = min(factor, vmax / n)
        out *= factor
        if factor < 1.0:
            notes.append(f"speed limited x{factor:.3g}")
        last = self._last
        lo_f, hi_f = 0.0, 1.0  # find the largest blend t: last + t (out - last) within accel limits
        for i in range(self.arms):
            for sl, amax in ((slice(0, 3), c.max_accel_m_s2), (slice(3, 6), c.max_angular_accel_rad_s2)):
                dv = float(np.linalg.norm(out[i, sl] - last[i, sl]))
                if dv > amax * dt_s:
                    hi_f = min(hi_f, amax * dt_s / dv)
        out = last + max(lo_f, hi_f) * (out - last)
        for i in range(self.arms):
            # workspace: the speed towards a wall is at most (distance to it) / horizon, so a gripper
            # slows down smoothly and, even with the robot's own lag, never crosses the box
            p = grippers[i].p
            for a in range(3):
                if out[i, a] < 0:
                    cap = max(0.0, p[a] - self.lo[a]) / self.wall_horizon_s
                    if -out[i, a] > cap:
                        out[i, a] = -cap
                        notes.append(f"gripper {i} near workspace bound")
                elif out[i, a] > 0:
                    cap = max(0.0, self.hi[a] - p[a]) / self.wall_horizon_s
                    if out[i, a] > cap:
                        out[i, a] = cap
                        notes.append(f"gripper {i} near workspace bound")
        # separation: the next distance never exceeds max_separation. The relative velocity along
        # the grippers' axis is chosen so that (d + v_u dt)^2 + |v_perp dt|^2 <= max^2 (the
        # perpendicular part scaled down if it alone would exceed it); beyond the limit the arms
        # close in, at most at max speed.
        pa = grippers[0].p if self.arms == 2 else self.base.p  # type: ignore[union-attr]  # base set for one arm
        pb = grippers[-1].p
        va = out[0, :3] if self.arms == 2 else np.zeros(3)
        vb = out[-1, :3]
        d = pb - pa
        dist = float(np.linalg.norm(d))
        rel = (vb - va) * dt_s
        smax = self.max_separation
        if dist > 0 and float(np.linalg.norm(d + rel)) > min(smax, max(dist, smax)) + 1e-15:
            u = d / dist
            along = float(rel @ u)
            perp = rel - along * u
            goal = min(smax, dist) if dist <= smax else max(smax, dist - c.max_speed_m_s * dt_s)
            pn = float(np.linalg.norm(perp))
            if pn > goal:
                perp *= goal / pn * (1 - 1e-9)
                pn = float(np.linalg.norm(perp))
            new_along = math.sqrt(max(goal * goal - pn * pn, 0.0)) - dist
            new_along = min(along, new_along)
            corr = (along - new_along) * u + (rel - along * u - perp)
            corr_v = corr / dt_s
            if self.arms == 2:
                out[0, :3] += 0.5 * corr_v
                out[1, :3] -= 0.5 * corr_v
            else:
                out[-1, :3] -= corr_v
            notes.append(f"separation limited to {smax:.3f} m")
        self._last = out.copy()
        return Verdict(out, notes="; ".join(notes), speed_scale=factor)

    def hold(self) -> np.ndarray:
        """Zero twists (a held cycle); the acceleration limit is the robot's to honour."""
        self._last = np.zeros((self.arms, 6))
        return self._last.copy()
