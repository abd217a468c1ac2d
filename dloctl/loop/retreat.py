"""The path since the best error, and the retreats along it (the divergence guard's retreat,
``controller.divergence.retreat``, and the end-of-trial return, ``task.return_to_best``).

The arms retrace the grippers' path since the best error backwards, waypoint by waypoint, to the best
poses: the quasi-static object goes back through the shapes it came by (straight to the best poses it
could cross a fold it never crossed on the way out and land on another branch). Poses are world-frame
gripper poses; times are the loop clock's active time [s].
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dloctl.config import DivergenceConfig, TaskConfig
from dloctl.contracts import Pose
from dloctl.loop.progress import DivergenceGuard
from dloctl.loop.state import LoopState
from dloctl.rod.so3 import log_so3

__all__ = ["PATH_STEP_M", "PATH_STEP_RAD", "PATH_MAX", "BACK_M", "BACK_RAD", "near", "record_path",
           "begin_retrace", "retreat_done", "start_retreat", "return_to_best"]

PATH_STEP_M, PATH_STEP_RAD = 2e-3, 2e-2  # waypoints of the path since the best error this far apart (either)
PATH_MAX = 4000  # waypoints kept; beyond, every other one is dropped
BACK_M, BACK_RAD = 1e-3, 1e-2  # a retreat is back at the best poses within these


def near(grippers: list[Pose], poses: list[Pose], tol_m: float, tol_rad: float) -> bool:
    """Every gripper within ``tol_m`` and ``tol_rad`` (rotation angle) of its pose."""
    return all(np.linalg.norm(g.p - t.p) <= tol_m and np.linalg.norm(log_so3(g.R @ t.R.T)) <= tol_rad
               for g, t in zip(grippers, poses, strict=True))


def record_path(st: LoopState, grippers: list[Pose]) -> None:
    """Keep the best error's poses and the waypoints since (a new best restarts the path)."""
    if np.isfinite(st.mean) and st.mean < st.best_mean:
        st.best_mean, st.best_grippers, st.path = st.mean, list(grippers), []
    elif st.best_grippers is not None and not near(grippers, st.path[-1] if st.path else st.best_grippers, PATH_STEP_M, PATH_STEP_RAD):
        st.path.append(list(grippers))
        if len(st.path) > PATH_MAX:  # a long wander: keep every other waypoint
            st.path = st.path[1::2]


def begin_retrace(st: LoopState, current: Callable[[], list[Pose]]) -> None:
    """Start retracing the path to the best poses (``current()``, the grippers now, when no best error
    was recorded yet)."""
    best = st.best_grippers if st.best_grippers is not None else list(current())
    st.retreat_path = [best, *st.path]  # popped from the end: the newest waypoint first
    st.retreat_to = st.retreat_path.pop()


def retreat_done(st: LoopState, grippers: list[Pose], now: float) -> bool:
    """At the next waypoint: on to the one after; True once back at the best poses (BACK_M, BACK_RAD)
    or out of time (``now`` past ``st.retreat_until``)."""
    assert st.retreat_to is not None
    if now >= st.retreat_until:
        return True
    if st.retreat_path and near(grippers, st.retreat_to, PATH_STEP_M / 2, PATH_STEP_RAD / 2):
        st.retreat_to = st.retreat_path.pop()
        return False
    return not st.retreat_path and near(grippers, st.retreat_to, BACK_M, BACK_RAD)


def start_retreat(st: LoopState, reaction: str, dv: DivergenceGuard, now: float, d: DivergenceConfig,
                  current: Callable[[], list[Pose]]) -> str:
    """The guard reacted: drive the arms back to the poses of the best error (the object, elastic,
    returns to the shape it had there unless it snapped to another branch), then re-estimate and go
    on at the guard's reduced gain — or, at its last level (or the ``max_retreats``-th retreat), end
    the trial there. Returns the event text."""
    st.retreats += 1
    last = reaction == DivergenceGuard.STOP or st.retreats > d.max_retreats
    if last:
        st.retreat_end = (f"diverging: {dv.describe(st.mean)}; {st.retreats - 1} retreats to the best shape and "
                          "re-estimating did not help")
    begin_retrace(st, current)
    st.retreat_until = now + d.retreat_timeout_s
    return (f"divergence guard ({reaction}): {dv.describe(st.mean)}; retreat {st.retreats} to the poses of the best "
            f"error {st.best_mean:.2f} mm" + (", then ending the trial" if last else f", then gain x{dv.gain_factor:g}"))


def return_to_best(st: LoopState, reason: str, now: float, task: TaskConfig, current: Callable[[], list[Pose]]) -> str:
    """A trial ending not converged (``reason``) more than ``task.return_margin_mm`` above its best
    error: start the return to the best poses, after which it ends with ``reason``, and return the
    event saying so; "" (end now) otherwise."""
    if not task.return_to_best or st.best_grippers is None or not (st.mean > st.best_mean + task.return_margin_mm):
        return ""
    st.retreat_end = reason
    begin_retrace(st, current)
    st.retreat_until = now + task.return_timeout_s
    return f"ending ({reason}): returning the arms to the poses of the best error {st.best_mean:.2f} mm"
