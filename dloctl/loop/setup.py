"""Building a trial's robot and task from its run config, before anything else is built.

The runner (:class:`dloctl.loop.runner.Trial`) and the sweep's repeatability reference
(:mod:`dloctl.sweep.reference`, which needs the task but no loop) share these steps, so a reference
target is the very one its seed's trial draws: the same plugin context, the same generator, consumed in
the same order (robot first, then the task).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from dloctl import registry
from dloctl.config import RunConfig, build_model, validate_task
from dloctl.contracts import PluginContext, SimulatedWorld, SimulatingRobot
from dloctl.errors import ConfigError
from dloctl.loop.progress import DEADLINE_PERIODS
from dloctl.loop.task import TrialTask, pose_from_list, set_up_task

__all__ = ["trial_context", "build_robot", "SimulatedSetUp", "simulated_task"]


def trial_context(cfg: RunConfig) -> PluginContext:
    """The plugin context of a trial: the configured model, the validated marker arclengths [m], the
    arms, the one-arm base pose, the run's seeded generator, the period and the safety limits. Raises
    ConfigError for an invalid object, task or base pose."""
    model = build_model(cfg.object)
    marker_s = validate_task(cfg.object, cfg.task)
    arms = cfg.task.arms
    base = pose_from_list(cfg.task.base_pose, "task.base_pose") if arms == 1 else None
    dt = cfg.controller.dt_s
    return PluginContext(model=model, marker_s=marker_s, arms=arms, rng=np.random.default_rng(cfg.seed),
                         base_pose=base, dt_s=dt, safety=cfg.controller.safety,
                         command_gap_s=DEADLINE_PERIODS * dt if cfg.clock == "frame" else dt)


def build_robot(cfg: RunConfig, ctx: PluginContext) -> Any:
    """Build (no I/O) the configured robot; a simulating one's world is verified and put in ``ctx``."""
    robot = registry.build("robot", cfg.robot.name, cfg.robot.params, ctx)
    if isinstance(robot, SimulatingRobot):
        registry.verify("robot", cfg.robot.name, robot.world, SimulatedWorld)
        ctx.world = robot.world
    return robot


@dataclass
class SimulatedSetUp:
    """A simulated trial set up, not run: its context, its opened simulating robot and its task."""

    context: PluginContext
    robot: Any
    task: TrialTask

    def close(self) -> None:
        """Close the robot (never raises)."""
        with contextlib.suppress(Exception):
            self.robot.close()


def simulated_task(cfg: RunConfig, purpose: str = "this") -> SimulatedSetUp:
    """Set up the task of ``cfg`` on its simulating robot, exactly as its trial would, without building
    the other plugins. Raises ConfigError (saying ``purpose`` needs one) if the robot does not simulate."""
    ctx = trial_context(cfg)
    robot = build_robot(cfg, ctx)
    if not isinstance(robot, SimulatingRobot):
        raise ConfigError(f"{purpose} needs a simulating robot (robot=sim_rod) to draw its target")
    robot.open()
    try:
        task = set_up_task(cfg.task, cfg.object.name, ctx.model, ctx.marker_s, ctx.rng, ctx.base_pose, robot)
    except BaseException:
        with contextlib.suppress(Exception):
            robot.close()
        raise
    return SimulatedSetUp(ctx, robot, task)
