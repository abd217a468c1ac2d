"""What the simulated robots share (``sim_rod``, ``der_rod``; a third party's simulated plant may use it too).

Plugins do not import each other (``.importlinter``), so the parts every simulated robot needs live here:

- :class:`TrueObjectConfig` and :func:`true_object_model`: the true object as the controller's model with
  stiffness factors, anisotropy, a piecewise stiffness profile along s and a rest curvature.
- :class:`GripperLimits`, :func:`limit_twists`, :func:`advance_poses` and :class:`SimulatedGrippers`:
  kinematic grippers that follow the commanded twists under speed and acceleration limits, with the
  Robot protocol's ``grippers``/``hold``/``stop``/``velocities``.
- :class:`BranchFollowingWorld`, :func:`jump_bound` and :func:`midpose`: the true object between its
  clamps, following its quasi-static equilibrium branch as the clamps move. A plant supplies only its
  equilibrium solver (``_solve``) and how it reads the markers off its shape.

World frame, SI units throughout. Twists are (v [m/s], ω [rad/s]) in the world frame; a pose is
integrated as p + v dt, R <- exp(ω dt) R.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Generic, TypeVar

import numpy as np

from dloctl.contracts import EquilibriumShape, Pose  # EquilibriumShape: re-exported (branch following reads its p)
from dloctl.errors import ConfigError, ConvergenceError, HardwareError
from dloctl.rod import RodModel
from dloctl.rod.so3 import exp_so3, log_so3
from dloctl.validation import spec

__all__ = [
    "BranchFollowingWorld",
    "EquilibriumShape",
    "GripperLimits",
    "MAX_HALVINGS",
    "SimulatedGrippers",
    "TrueObjectConfig",
    "advance_poses",
    "check_gripper_limits",
    "jump_bound",
    "limit_twists",
    "midpose",
    "true_object_model",
]

LIMIT_NAMES = ("max_speed_m_s", "max_angular_speed_rad_s", "max_accel_m_s2", "max_angular_accel_rad_s2")
MAX_HALVINGS = 4  # a move that still jumps after this many halvings (1/16 of it) is a snap-through


# ---------------------------------------------------------------------------------------------- the true object
@dataclass
class TrueObjectConfig:
    """The true object relative to the controller's model (``robot.params`` of a simulated robot).

    Stiffness factors multiply the controller's model (2.0 = the true object is twice as stiff as the
    model believes); ``anisotropy`` is the true EIy / EIx on top of them; ``profile_breaks`` (fractions
    of L) and ``profile_factors`` make the stiffness piecewise along s; ``rest_curvature`` is the true
    u* [1/m] in the local frame.
    """

    bending_factor: float = spec(2.0, gt=0, le=1000.0)
    torsion_factor: float = spec(2.0, gt=0, le=1000.0)
    axial_factor: float = spec(1.0, gt=0, le=1000.0)
    anisotropy: float = spec(1.0, gt=0, le=1000.0)  # true EIy / EIx on top of the factors
    rest_curvature: list[float] = spec([0.0, 0.0, 0.0], ge=-1000.0, le=1000.0, length=3, unit="1/m")  # true u* [1/m], local
    profile_breaks: list[float] = spec([], ge=0, le=1.0, ordered=True, max_length=101)  # fractions of L, e.g. [0, 0.3, 1]
    profile_factors: list[float] = spec([], gt=0, le=1000.0, max_length=100)  # stiffness factor per piece


def true_object_model(model: RodModel, cfg: TrueObjectConfig, plugin: str, shear_factor: float = 1.0) -> RodModel:
    """The true object's parameters: ``model`` (the controller's) with ``cfg``'s factors, profile and rest
    curvature, and GA scaled by ``shear_factor``. Raises ConfigError naming ``plugin`` (``robot sim_rod:
    ...``) when the model refuses them (e.g. a profile whose factors do not match its breaks)."""
    try:
        true = model.scaled(
            bending=(cfg.bending_factor, cfg.bending_factor * cfg.anisotropy),
            torsion=cfg.torsion_factor,
            axial=cfg.axial_factor,
            shear=shear_factor,
        )
        if cfg.profile_factors:
            true = true.with_profile((np.asarray(cfg.profile_breaks) * model.length).tolist(), cfg.profile_factors)
        if any(cfg.rest_curvature):
            true = true.with_options(rest_curvature=np.asarray(cfg.rest_curvature, dtype=float))
    except ValueError as err:
        raise ConfigError(f"robot {plugin}: {err}") from None
    return true


# ---------------------------------------------------------------------------------------------- grippers
@dataclass
class GripperLimits:
    """The simulated grippers' limits (``robot.params``): speed and acceleration, linear and angular, each
    on the norm of the 3-vector, per arm."""

    max_speed_m_s: float = spec(0.25, gt=0, le=10.0, unit="m/s")
    max_angular_speed_rad_s: float = spec(1.5, gt=0, le=100.0, unit="rad/s")
    max_accel_m_s2: float = spec(2.0, gt=0, le=1000.0, unit="m/s^2")
    max_angular_accel_rad_s2: float = spec(12.0, gt=0, le=10000.0, unit="rad/s^2")


def check_gripper_limits(limits: GripperLimits, plugin: str) -> None:
    """ConfigError unless every limit is > 0 (NaN is refused too). The registry already checks the
    declared ranges; this guards a robot built directly from a hand-made config."""
    for name in LIMIT_NAMES:
        if not getattr(limits, name) > 0:
            raise ConfigError(f"robot {plugin}: {name} must be > 0, got {getattr(limits, name)!r}")


def limit_twists(wanted: np.ndarray, current: np.ndarray, limits: GripperLimits, dt_s: float) -> np.ndarray:
    """(n_arms, 6) the twists reached after ``dt_s`` [s] from ``current`` towards ``wanted`` (both (n_arms, 6),
    world frame, v [m/s] in 0:3, ω [rad/s] in 3:6).

    Per arm and per part: the wanted vector is scaled down to the speed limit when its norm exceeds it,
    then the change from the current one is scaled down to the acceleration limit times ``dt_s`` when
    its norm exceeds that (the change keeps its direction)."""
    new = np.empty_like(wanted)
    parts = ((slice(0, 3), limits.max_speed_m_s, limits.max_accel_m_s2),
             (slice(3, 6), limits.max_angular_speed_rad_s, limits.max_angular_accel_rad_s2))
    for i in range(wanted.shape[0]):
        for sl, vmax, amax in parts:
            want = wanted[i, sl]
            speed = float(np.linalg.norm(want))
            if speed > vmax:
                want = want * (vmax / speed)
            dv = want - current[i, sl]
            dnorm = float(np.linalg.norm(dv))
            if dnorm > amax * dt_s:
                dv = dv * (amax * dt_s / dnorm)
            new[i, sl] = current[i, sl] + dv
    return new


def advance_poses(poses: list[Pose], twists: np.ndarray, dt_s: float) -> list[Pose]:
    """The poses after moving each by its twist (row of ``twists`` (n_arms, 6), world frame) for ``dt_s``
    [s]: p + v dt and exp(ω dt) R (the rotation about world axes through the pose's origin)."""
    return [Pose(p.p + twists[i, :3] * dt_s, exp_so3(twists[i, 3:] * dt_s) @ p.R) for i, p in enumerate(poses)]


class SimulatedGrippers:
    """Kinematic grippers, the base of the simulated robots (world frame, SI).

    The grippers sit where they were placed and follow the commanded twists under ``limits``
    (:func:`limit_twists`); after :meth:`stop` every command is taken as zero. A subclass names itself
    in ``plugin`` (for messages), calls :meth:`_place_grippers` / :meth:`_move_grippers` in its ``place``
    and ``command`` and then settles its object. ``time_s`` is the simulated time [s] the commands have
    advanced.
    """

    plugin: ClassVar[str] = "simulated"

    def __init__(self, limits: GripperLimits, arms: int) -> None:
        check_gripper_limits(limits, self.plugin)
        self.limits = limits
        self.arms = arms
        self._poses: list[Pose] = []
        self._twist = np.zeros((arms, 6))
        self.time_s = 0.0
        self.stopped = False

    def _place_grippers(self, poses: list[Pose]) -> None:
        """Put the grippers at (copies of) ``poses``, at rest. ConfigError unless one pose per arm."""
        if len(poses) != self.arms:
            raise ConfigError(f"robot {self.plugin}: {len(poses)} initial poses for {self.arms} arms")
        self._poses = [Pose(np.array(p.p, float), np.array(p.R, float)) for p in poses]
        self._twist[:] = 0.0

    def _move_grippers(self, twists: np.ndarray, dt_s: float) -> None:
        """Follow ``twists`` ((n_arms, 6) or flat, world frame) for ``dt_s`` [s] under the limits."""
        tw = np.asarray(twists, dtype=float).reshape(self.arms, 6)
        if self.stopped:
            tw = np.zeros_like(tw)
        self._twist = limit_twists(tw, self._twist, self.limits, dt_s)
        self._poses = advance_poses(self._poses, self._twist, dt_s)
        self.time_s += dt_s

    def grippers(self) -> list[Pose]:
        """Copies of the gripper poses (world frame)."""
        return [Pose(p.p.copy(), p.R.copy()) for p in self._poses]

    def hold(self) -> None:
        """Stand still now (the next command starts from rest)."""
        self._twist[:] = 0.0

    def stop(self) -> None:
        """Stand still and take every later command as zero (idempotent)."""
        self._twist[:] = 0.0
        self.stopped = True

    def velocities(self) -> np.ndarray:
        """Current gripper twists (n_arms, 6) after the limits, world frame."""
        return self._twist.copy()

    def open(self) -> None:
        """Nothing to connect: the simulation is built with the plugin."""

    def close(self) -> None:
        """Stop the grippers."""
        self.stop()


# ---------------------------------------------------------------------------------------------- the branch
ShapeT = TypeVar("ShapeT", bound=EquilibriumShape)


def jump_bound(a: tuple[Pose, Pose], b: tuple[Pose, Pose], length_m: float) -> float:
    """The largest change of the shape [m] (max over its points of |Δp|) still taken as following the
    branch when the ends move from ``a`` to ``b``: 5 (larger end translation + larger end rotation
    angle × L) + 0.002 L. A quasi-static move changes the shape by a few times the ends' motion; a
    warm-started solve that lands on another branch moves it by a fraction of L."""
    moved = max(float(np.linalg.norm(b[0].p - a[0].p)), float(np.linalg.norm(b[1].p - a[1].p)))
    turned = max(float(np.linalg.norm(log_so3(b[0].R @ a[0].R.T))), float(np.linalg.norm(log_so3(b[1].R @ a[1].R.T))))
    return 5.0 * (moved + turned * length_m) + 0.002 * length_m


def midpose(a: Pose, b: Pose) -> Pose:
    """The pose halfway from ``a`` to ``b``: the midpoint of the positions and half the rotation
    b.R a.R^T (about world axes) applied to a.R."""
    return Pose(0.5 * (a.p + b.p), exp_so3(0.5 * log_so3(b.R @ a.R.T)) @ a.R)


class BranchFollowingWorld(ABC, Generic[ShapeT]):
    """The true object between its clamps (``SimulatedWorld``; world frame, SI). ``arms`` = 2: s = 0 and
    s = L follow grippers 0 and 1; ``arms`` = 1: s = 0 is clamped at ``base_pose`` and gripper 0 holds s = L.

    A subclass names itself in ``plugin``, implements ``_solve`` (an equilibrium between two end poses,
    warm-started from a guess or from scratch; may raise ConvergenceError) and ``markers``. ``model`` is
    the true object's (its length sets the jump test), ``marker_s`` the markers' true arclengths [m],
    ``solves`` counts equilibria, ``snaps`` snap-throughs: jumps to another branch that substeps could
    not avoid.
    """

    plugin: ClassVar[str] = "simulated"

    def __init__(self, model: RodModel, marker_s: np.ndarray, arms: int, base_pose: Pose | None) -> None:
        self.model = model
        self.marker_s = np.asarray(marker_s, dtype=float)  # where the markers really are along the object [m]
        self.arms = arms
        self.base_pose = base_pose
        self.shape: ShapeT | None = None
        self.solves = 0
        self.snaps = 0
        self._ends: tuple[Pose, Pose] | None = None  # the end poses of ``shape``

    @abstractmethod
    def _solve(self, start: Pose, end: Pose, guess: ShapeT | None) -> ShapeT:
        """The object's equilibrium between ``start`` (s = 0) and ``end`` (s = L), from ``guess`` or, with
        None, from scratch (then a stable one). Raises ConvergenceError."""

    @abstractmethod
    def markers(self) -> np.ndarray:
        """True marker positions (n_c, 3) [m]; HardwareError before placement (:meth:`placed`)."""

    def markers_of(self, shape: ShapeT) -> np.ndarray:
        """Where ``shape`` puts the true markers (n_c, 3) [m] (for :meth:`marker_map`); a subclass that
        can tell implements it."""
        raise NotImplementedError(f"{self.plugin}: no marker positions of a shape other than the current one")

    def placed(self) -> ShapeT:
        """The current shape; HardwareError before the object has been placed."""
        if self.shape is None:
            raise HardwareError("the simulated object has not been placed yet")
        return self.shape

    def end_poses(self, grippers: list[Pose]) -> tuple[Pose, Pose]:
        """(s = 0, s = L) end poses held by ``grippers``; with one arm s = 0 is ``base_pose``."""
        if self.arms == 2:
            return grippers[0], grippers[1]
        if self.base_pose is None:
            raise ConfigError(f"robot {self.plugin}: one arm needs the s = 0 clamp (task.base_pose)")
        return self.base_pose, grippers[0]

    def equilibrium(self, start: Pose, end: Pose, guess: ShapeT | None = None) -> ShapeT:
        """An equilibrium between two end poses, from ``guess`` or from scratch (counted in ``solves``)."""
        self.solves += 1
        return self._solve(start, end, guess)

    def marker_map(self, step_m: float = 1e-4, step_rad: float = 1e-3) -> np.ndarray:
        """(3 n_c, 6 arms): the true markers' derivative with respect to the grasped ends' poses at the
        current shape (world frame; per end the position [m], then the world-frame rotation vector of an
        orientation change [rad]; s = 0 first with two arms, s = L only with one). Central differences:
        each end moved by ±``step_m`` along each world axis and turned by ±``step_rad`` about it, the
        equilibrium warm-started from the current shape — neither counted in ``solves`` nor kept (the
        object stays where it is). HardwareError before placement; ConvergenceError where a moved end
        has no equilibrium next to this one."""
        shape = self.placed()
        assert self._ends is not None  # set with shape by settle()
        ends = list(self._ends)
        grasped = [0, 1] if self.arms == 2 else [1]
        out = np.empty((3 * self.marker_s.size, 6 * len(grasped)))
        for a, e in enumerate(grasped):
            g = ends[e]
            for c in range(6):
                h = step_m if c < 3 else step_rad
                cols = []
                for sign in (1.0, -1.0):
                    d = np.zeros(3)
                    d[c % 3] = sign * h
                    moved = list(ends)
                    moved[e] = Pose(g.p + d, g.R) if c < 3 else Pose(g.p, exp_so3(d) @ g.R)
                    cols.append(self.markers_of(self._solve(moved[0], moved[1], shape)).reshape(-1))
                out[:, 6 * a + c] = (cols[0] - cols[1]) / (2.0 * h)
        return out

    def reset(self) -> None:
        """Forget the current shape: the next :meth:`settle` solves from scratch."""
        self.shape = None
        self._ends = None

    def settle(self, start: Pose, end: Pose) -> ShapeT:
        """Move the ends and let the object settle, following its current equilibrium branch.

        The move is warm-started from the current shape; if the solve fails or the shape jumps by more
        than :func:`jump_bound`, the move is halved (up to ``MAX_HALVINGS`` times; a shooting iterate or
        a minimiser can land on another branch when the step is large). A jump that persists at the
        finest substep is a real snap-through (a fold of the branch), accepted and counted in ``snaps``;
        a failure there falls back to a solve from scratch. ``shape`` follows the substeps as they are
        reached, so after a ConvergenceError it is the last shape the object reached.
        """
        ends = None if self.shape is None else self._ends
        shape = self.equilibrium(start, end, None) if ends is None else self._follow(ends, (start, end), depth=0)
        self.shape = shape
        self._ends = (start, end)
        return shape

    def _follow(self, a: tuple[Pose, Pose], b: tuple[Pose, Pose], depth: int) -> ShapeT:
        """The shape at ends ``b`` reached from ``shape`` (at ends ``a``), halving the move on a jump."""
        prev = self.placed()
        bound = jump_bound(a, b, self.model.length)
        shape: ShapeT | None
        try:
            shape = self.equilibrium(b[0], b[1], prev)
        except ConvergenceError:
            shape = None
        if shape is not None and float(np.abs(shape.p - prev.p).max()) <= bound:
            return shape
        if depth < MAX_HALVINGS:
            mid = (midpose(a[0], b[0]), midpose(a[1], b[1]))
            self.shape = self._follow(a, mid, depth + 1)  # the object has reached the midway shape
            return self._follow(mid, b, depth + 1)
        self.snaps += 1
        return shape if shape is not None else self.equilibrium(b[0], b[1], None)
