"""Repeatability trials: one target, initial shapes perturbed around a reference trial's.

The reference trial (seed ``reference_seed``) is set up — not run — in the sweep's parent process: its
random attainable target becomes ``task.target=points`` for every trial, and its initial gripper poses,
moved by a seeded random offset per trial, become ``task.initial=poses``. Each perturbed pose is
checked to hold the true object in a stable equilibrium before it is used.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dloctl.errors import ConfigError, ConvergenceError
from dloctl.loop.setup import SimulatedSetUp, simulated_task
from dloctl.sweep.battery import PerturbationConfig
from dloctl.sweep.plan import TrialSpec

__all__ = ["Reference", "reference_of", "perturbed_poses", "repeatability_trials"]


class Reference:
    """What the trials share: target marker points (n_c, 3) [m], the target's shape (41 points) and
    the reference trial's initial gripper poses (per arm x, y, z, rotation vector) [m, rad]."""

    def __init__(self, seed: int, target: np.ndarray, target_shape: list[list[float]] | None,
                 initial_poses: list[list[float]]) -> None:
        self.seed = seed
        self.target = target
        self.target_shape = target_shape
        self.initial_poses = initial_poses

    def to_json(self) -> dict[str, Any]:
        return {"seed": self.seed, "target_points": self.target.tolist(), "target_shape": self.target_shape,
                "initial_poses": self.initial_poses}


def reference_of(rc: Any) -> tuple[Reference, SimulatedSetUp]:
    """Set up (not run) the task of RunConfig ``rc`` as its trial would (:func:`simulated_task`: the
    robot and the task only); return its Reference and the set-up (close it)."""
    from dloctl.loop.runner import shape_points
    from dloctl.rod.so3 import log_so3

    setup = simulated_task(rc, "a repeatability battery")
    poses = [[*g.p.tolist(), *log_so3(g.R).tolist()] for g in setup.robot.grippers()]
    shape = shape_points(setup.task.target_shape) if setup.task.target_shape is not None else None
    return Reference(rc.seed, np.asarray(setup.task.target, dtype=float), shape, poses), setup


def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point uniformly distributed in the ball of ``radius`` (3,)."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v) * radius * rng.uniform() ** (1.0 / 3.0)


def perturbed_poses(setup: SimulatedSetUp, reference: Reference, perturbation: PerturbationConfig,
                    rng: np.random.Generator, separation_margin: float, tries: int = 20) -> list[list[float]]:
    """The reference's initial poses moved within ``perturbation``, such that the true object has a
    stable equilibrium and the grippers stay within the supervisor's separation limit
    (``controller.safety.separation_margin``: at most L (1 - margin) apart)."""
    from dloctl.contracts import Pose
    from dloctl.rod.so3 import exp_so3, log_so3

    world = setup.context.world
    length = setup.context.model.length
    max_sep = length * (1.0 - separation_margin)
    last = "no try"
    for _ in range(tries):
        poses = []
        for row in reference.initial_poses:
            v = np.asarray(row, dtype=float)
            p = v[:3] + _ball(rng, perturbation.translation_m)
            R = exp_so3(_ball(rng, perturbation.rotation_rad)) @ exp_so3(v[3:])
            poses.append(Pose(p, R))
        if len(poses) == 2 and np.linalg.norm(poses[1].p - poses[0].p) >= max_sep:
            last = "grippers beyond the separation limit"
            continue
        try:
            shape = world.equilibrium(*world.end_poses(poses))
        except ConvergenceError as err:
            last = str(err)
            continue
        if shape.stable is False:
            last = "unstable equilibrium"
            continue
        return [[*q.p.tolist(), *log_so3(q.R).tolist()] for q in poses]
    raise ConfigError(
        f"no valid perturbed initial shape in {tries} tries around the reference trial ({last}); "
        "reduce initial_perturbation"
    )


def repeatability_trials(
    rc: Any, seeds: list[int], perturbation: PerturbationConfig
) -> tuple[Reference, list[TrialSpec]]:
    """Trials reaching the target of RunConfig ``rc`` (its seed is the reference seed) from perturbed
    initial shapes, one per seed; the perturbation of seed k is drawn from ``default_rng([ref, k])``."""
    reference, setup = reference_of(rc)
    try:
        specs = []
        for seed in seeds:
            rng = np.random.default_rng([reference.seed, seed])
            poses = perturbed_poses(setup, reference, perturbation, rng, rc.controller.safety.separation_margin)
            specs.append(TrialSpec(seed, {
                "task.target": "points", "task.target_points": reference.target.tolist(),
                "task.initial": "poses", "task.initial_poses": poses,
            }))
    finally:
        setup.close()
    return reference, specs
