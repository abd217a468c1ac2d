"""Driving real arms to ``task.initial_poses`` before the loop (``task.initial=poses`` on hardware)."""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from dloctl.config import ControllerConfig, TaskConfig
from dloctl.contracts import Pose, RestingRobot
from dloctl.control.law import pose_twist
from dloctl.control.safety import Supervisor
from dloctl.errors import HardwareError
from dloctl.loop.progress import LoopClock
from dloctl.loop.retreat import near

__all__ = ["approach", "REST_TIMEOUT_S"]

REST_TIMEOUT_S = 1.0  # the longest the loop waits for the arms to come to rest before a long computation [s]


def approach(robot: Any, poses: list[Pose], task: TaskConfig, c: ControllerConfig, length: float, arms: int,
             base: Pose | None) -> None:
    """Drive real arms to ``poses`` (world frame) before the loop: eq. (3)'s proportional twists at
    ``task.approach_speed_fraction`` of the safety limits, through the supervisor (object length
    ``length`` [m]), paced at dt_s on the monotonic clock. Raises HardwareError if the supervisor stops
    it or the poses are not reached within ``task.approach_timeout_s``."""
    f = task.approach_speed_fraction
    limits = replace(c.safety, max_speed_m_s=c.safety.max_speed_m_s * f, max_angular_speed_rad_s=c.safety.max_angular_speed_rad_s * f)
    sup = Supervisor(limits, length, arms, base)
    clock = LoopClock(False, c.dt_s, time.perf_counter(), paced=True)
    tol_t, tol_r = task.approach_tolerance_m, 10 * task.approach_tolerance_m
    while True:
        grippers = robot.grippers()
        if near(grippers, poses, tol_t, tol_r):
            # at rest before the set-up goes on (its t = 0 search may take hundreds of ms): a RestingRobot
            # waits until its motions have ended, any other holds
            if isinstance(robot, RestingRobot):
                robot.hold_until_rest(REST_TIMEOUT_S)
            else:
                robot.hold()
            return
        if clock.wall() - clock.t_wall0 > task.approach_timeout_s:
            robot.stop()
            raise HardwareError(f"task.initial=poses: the arms did not reach task.initial_poses within {task.approach_timeout_s:.0f} s")
        raw = np.array([pose_twist(g, t, c.translation_gain, c.rotation_gain, math.inf, math.inf) for g, t in zip(grippers, poses, strict=True)])
        verdict = sup.filter(raw, grippers, c.dt_s)
        stop = verdict.stop_reason or sup.stop_check(math.nan, 0.0, grippers)
        if stop:
            robot.stop()
            raise HardwareError(f"task.initial=poses: approach stopped by the supervisor: {stop}")
        robot.command(verdict.twists, c.dt_s)
        clock.wait()
