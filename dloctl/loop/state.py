"""What the loop carries from cycle to cycle, and what one cycle hands from one act to the next.

:class:`LoopState` lives for a whole trial (a summary of a cut-short trial reads it); :class:`Sensed`
(the cycle's read), :class:`StepResult` (the shape step's by-products) and :class:`Acted` (the
cycle's update and write) live for one cycle and are what the record builder reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dloctl.contracts import Frame, JacobianResult, Pose
from dloctl.control.fold import FoldGuard
from dloctl.loop.progress import CosineWindow, DivergenceGuard, LoopClock, ProgressMonitor
from dloctl.rod import Gamma0

__all__ = ["LoopState", "Sensed", "StepResult", "Acted"]


@dataclass
class LoopState:
    """What the loop carries from cycle to cycle (and what a summary of a cut-short trial reads)."""

    clock: LoopClock
    progress: ProgressMonitor
    cosines: CosineWindow
    guard: FoldGuard | None
    end_targets: str
    divergence: DivergenceGuard | None = None
    hold_until: float = -math.inf  # active time until which the divergence guard holds the arms [s]
    best_mean: float = math.inf  # the smallest mean error measured on a complete frame [mm] ...
    best_grippers: list[Pose] | None = None  # ... and the gripper poses it was measured at
    retreat_to: list[Pose] | None = None  # a retreat's current waypoint: poses the arms return to
    path: list[list[Pose]] = field(default_factory=list)  # gripper waypoints since the best error (2 mm / 0.02 rad apart)
    retreat_path: list[list[Pose]] = field(default_factory=list)  # the waypoints still to retrace, the next last
    retreat_end: str = ""  # non-empty: the trial ends not_converged with this reason once back there
    retreat_until: float = math.inf  # active time by which the retreat gives up [s]
    retreats: int = 0
    grippers: list[Pose] | None = None  # the gripper poses read this cycle (world frame, s = 0 first)
    wrenches: Any = None  # the robot's wrenches read with this cycle's gripper poses
    k: int = 0
    mean: float = math.nan
    maxe: float = math.nan
    init_mean: float = math.nan
    markers: np.ndarray | None = None  # the last frame's markers (shapes.json's final_markers)
    gamma_hat: Gamma0 | None = None
    gamma_next: Gamma0 | None = None
    gain_pinv_prev: np.ndarray | None = None
    jac_prev: JacobianResult | None = None
    targets_out: list[Pose] = field(default_factory=list)
    last_sigma: float = math.nan
    since_update: int = 0
    held_cycles: int = 0
    guard_cycles: int = 0
    barrier_cycles: int = 0
    servo_probes: int = 0  # probing rounds of the measured-response servo (controller.servo)
    response_cycles: int = 0  # shape steps that stepped with controller.response's learned map (weight > 0)
    restart_holds: int = 0  # the arms held at rest for an estimator's fresh search (controller.restart_hold)
    commanded: bool = False  # a non-zero twist has been commanded in this loop (a hold before a search needs motion to stop)
    hold_fault: Exception | None = None  # a robot fault raised by that hold (re-raised after the estimator's update)
    cycle_ms: list[float] = field(default_factory=list)  # compute time of the updating cycles [ms]
    last_seq: int = -1  # the newest frame's sequence number seen so far
    last_new_frame_t: float = 0.0  # loop time at which it arrived [s]
    prev_markers: np.ndarray | None = None  # the last complete frame's markers (the cosine's measured motion)
    pending_event: str = ""  # a loop event to show in the next record


@dataclass
class Sensed:
    """One cycle's read (Algorithm 1's perception and robot state) and what the hold policy made of it.

    ``now``: loop time [s]; ``t0``/``t1``: perf_counter at the cycle's start / the perception's end [s];
    ``stale``: the frame's age [s]; ``errors``: (n_c,) marker errors [mm] (NaN without a complete frame);
    ``hold_reason``: non-empty when the arms hold this cycle; ``retreating``: driving back to the poses
    of the best error instead of a shape step."""

    now: float
    t0: float
    t1: float
    frame: Frame
    grippers: list[Pose]
    stale: float
    event: str
    gain: float
    paused: bool
    hold_reason: str
    retreating: bool
    errors: np.ndarray


@dataclass
class StepResult:
    """One shape step's by-products for the record."""

    model_pts: np.ndarray
    t3: float  # perf_counter at the end of the Jacobian (the law's time is measured from here) [s]
    fold_h: float = math.nan
    fold_active: bool = False
    fold_barrier: bool = False
    fault: str = ""  # non-empty: a non-finite Γ̂0, step or target; nothing was commanded from it
    model_shape: np.ndarray | None = None  # (SHAPE_NODES, 3) the model's rod at Γ̂0 [m], world
    servo: str = ""  # the measured-response servo's mode (model | probe | servo; "" when it is off)
    response: dict[str, Any] = field(default_factory=dict)  # controller.response's status ({} when it is off)


@dataclass
class Acted:
    """One cycle's update and write: the twists commanded (arms x 6, [m/s, rad/s], world), the step,
    the supervisor's notes, the stop reason ("" none), the timings [ms] and latencies."""

    twists: np.ndarray
    step: StepResult
    timing: dict[str, float]
    event: str
    updated: bool = False
    sigma_min: float = math.nan
    cosine: float = math.nan
    sup_notes: str = ""
    speed_scale: float = 1.0
    stop: str = ""
    t_updated: float = math.nan  # perf_counter at the end of the update (law and supervisor) [s]
    t_sent: float | None = None  # perf_counter when the command went out [s]
    command_latency_ms: float = math.nan
    wrenches: list[Any] = field(default_factory=list)
    robot_status: dict[str, Any] = field(default_factory=dict)
