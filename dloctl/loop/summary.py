"""The two documents of a trial that are not records: setup.json (:class:`RunSetup`, what it set out to
do) and summary.json (:class:`TrialSummary`, how it ended), built from the loop's state and task."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dloctl.config import RunConfig
from dloctl.contracts import Pose
from dloctl.loop.record import pose_list, shape_points
from dloctl.loop.records import RunSetup, TrialSummary
from dloctl.loop.shape_error import pose_errors, whole_shape_error
from dloctl.loop.state import LoopState
from dloctl.loop.task import TrialTask

__all__ = ["run_setup", "setup_document", "ends_error_of", "shape_error_of", "trial_summary"]


def setup_document(cfg: RunConfig, task: TrialTask, marker_s: np.ndarray, arms: int, length: float, clock_kind: str,
                   st: LoopState, initial_markers: np.ndarray, initial_grippers: list[Pose], truth: Any) -> dict[str, Any]:
    """setup.json's content (:class:`RunSetup`, as a mapping the sinks take): the task (world frame,
    [m]), the limits, the first frame's markers (n_c, 3) [m] and the grippers then; ``length`` [m] is
    the configured model's, ``truth`` a simulation's true object (None on hardware)."""
    c = cfg.controller
    return RunSetup(**{
        "object": cfg.object.name, "task": cfg.task.name, "seed": cfg.seed, "arms": arms,
        "marker_s": marker_s.tolist(), "n_markers": len(marker_s), "target": task.target.tolist(),
        "initial_markers": initial_markers.tolist(), "initial_mean_error_mm": st.init_mean,
        "tolerance_mm": cfg.task.tolerance_mm, "dt_s": c.dt_s, "run_dir": cfg.run_dir,
        "sigma_threshold": c.safety.sigma_min, "max_speed_m_s": c.safety.max_speed_m_s,
        "max_angular_speed_rad_s": c.safety.max_angular_speed_rad_s,
        "gain_bounds": [c.gain_min, c.gain_max], "gain_step": c.gain_step,
        "stale_timeout_s": c.safety.stale_timeout_s, "workspace_min": list(c.safety.workspace_min),
        "workspace_max": list(c.safety.workspace_max),
        "max_separation_m": length * (1 - c.safety.separation_margin),
        "target_shape": shape_points(task.target_shape) if task.target_shape is not None else None,
        "initial_shape": shape_points(task.initial_shape) if task.initial_shape is not None else None,
        "length": length,
        "initial_grippers": [pose_list(g) for g in initial_grippers],
        "target_grippers": [pose_list(g) for g in task.target_poses] or None,
        "clock": clock_kind,
        "object_truth": truth,
    }).to_dict()


def run_setup(cfg: RunConfig, task: TrialTask, marker_s: np.ndarray, arms: int, length: float, clock_kind: str,
              st: LoopState, initial_markers: np.ndarray, initial_grippers: list[Pose], truth: Any) -> RunSetup:
    """The trial's :class:`RunSetup` (arguments as :func:`setup_document`'s) typed as a reader of setup.json
    gets it: ``RunSetup.from_dict`` of the on-disk mapping (NaN for ``null``, plain floats and lists),
    so the sinks of a live trial and of a replayed one see the same setup."""
    return RunSetup.from_dict(setup_document(cfg, task, marker_s, arms, length, clock_kind, st, initial_markers,
                                             initial_grippers, truth))


def ends_error_of(grippers: list[Pose], target_poses: list[Pose], arms: int) -> dict[str, Any]:
    """Each rod end's position error [mm] and rotation angle [deg] (s = 0, s = L) from the grippers'
    measured poses against the target's (world frame; the grippers hold the ends, with one arm s = 0 is
    the clamp: 0 and 0); {} when either is unknown or not finite."""
    if len(grippers) != arms or len(target_poses) != arms or not all(
            np.all(np.isfinite(g.p)) and np.all(np.isfinite(g.R)) for g in grippers):
        return {}
    errs = [pose_errors(g, t) for g, t in zip(grippers, target_poses, strict=True)]
    pos, ang = [e[0] for e in errs], [e[1] for e in errs]
    if arms == 1:
        pos, ang = [0.0, *pos], [0.0, *ang]
    return {"end_position_error_mm": pos, "end_angle_error_deg": ang}


def shape_error_of(world_shape: Any, target_shape: Any) -> dict[str, Any]:
    """The whole shape's error against the target shape, where both are known (simulation); {} else
    (on hardware :func:`ends_error_of` gives what is measured: the ends)."""
    if world_shape is None or target_shape is None:
        return {}
    try:
        return whole_shape_error(world_shape, target_shape)
    except Exception:  # noqa: BLE001  # the summary of a trial must be written whatever the shapes hold
        return {}


def trial_summary(status: str, reason: str, tb: str, st: LoopState, cfg: RunConfig, wall_s: float, clock_kind: str,
                  *, snaps: int | None, stiffness_scale: float, estimated_model: dict[str, Any] | None,
                  shape_error: dict[str, Any]) -> TrialSummary:
    """The summary of the trial as far as it got (also for a trial cut short); ``wall_s``: wall time
    since the run started [s]."""
    med = float(np.median(st.cycle_ms)) if st.cycle_ms else math.nan
    jitter, max_dev = st.clock.jitter_ms()
    return TrialSummary(
        status=status, reason=reason, iterations=st.k, final_mean_error_mm=st.mean, final_max_error_mm=st.maxe,
        initial_mean_error_mm=st.init_mean, time_to_1mm_s=st.progress.time_to_1mm, duration_s=st.clock.now,
        wall_s=wall_s, object=cfg.object.name, task=cfg.task.name, seed=cfg.seed,
        held_cycles=st.held_cycles, compute_rate_hz=1e3 / med if med > 0 else math.nan,
        cycle_rate_hz=st.clock.cycle_rate_hz, wall_rate_hz=st.k / wall_s if st.k and wall_s > 0 else math.nan,
        mean_cosine=float(np.mean(st.cosines.values)) if st.cosines.values else math.nan,
        stiffness_scale=stiffness_scale, fold_guard_cycles=st.guard_cycles,
        estimated_model=estimated_model,
        fold_barrier_cycles=st.barrier_cycles, servo_probes=st.servo_probes,
        response_cycles=st.response_cycles, restart_holds=st.restart_holds, snaps=snaps, traceback=tb,
        clock=clock_kind, overruns=st.clock.overruns, period_jitter_ms=jitter, period_max_deviation_ms=max_dev,
        first_cycle_s=math.nan if st.clock.first_cycle_s is None else st.clock.first_cycle_s,
        best_mean_error_mm=st.best_mean if math.isfinite(st.best_mean) else math.nan,
        **shape_error,
    )
