"""The contracts between the loop and its plugins (``typing.Protocol``), and the data they exchange.

Four entry-point groups, one per Hydra config group of the same name:

===================  ============================================================================
``dloctl.perception``  marker positions on the object (:class:`Perception`)
``dloctl.estimator``   the rod's initial values Γ̂0 from the sensors (:class:`Estimator`)
``dloctl.jacobian``    the deformation Jacobian J_d = ∂p_c/∂Γ0 (:class:`Jacobian`)
``dloctl.robot``       the arms holding the object (:class:`Robot`)
===================  ============================================================================

An entry point names a class with a ``Config`` dataclass attribute (its parameters) and a constructor
``Plugin(config, context)``. Frames: everything is in the world frame, SI units; a pose is (p (3,) [m],
R (3, 3) local-to-world); a twist is (v (3,) [m/s], ω (3,) [rad/s]) in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from dloctl.rod import Gamma0, RodModel
    from dloctl.rod.ivp import PointPlan

__all__ = [
    "GROUPS",
    "Pose",
    "Frame",
    "PluginContext",
    "JacobianResult",
    "EstimatorInput",
    "Perception",
    "Estimator",
    "Jacobian",
    "Robot",
]

GROUPS = ("perception", "estimator", "jacobian", "robot")


@dataclass(frozen=True)
class Pose:
    """A gripper or rod-end pose: p (3,) [m] and R (3, 3) local-to-world, world frame."""

    p: np.ndarray
    R: np.ndarray


@dataclass(frozen=True)
class Frame:
    """One perception frame.

    Attributes:
        stamp_s: time the markers were observed [s] (simulation or wall clock, same as the loop's).
        markers: (n_c, 3) marker positions [m], world frame; NaN rows for markers not seen.
        seq: frame counter; the same seq as the previous read means no new frame arrived.
        dropped: frames lost since the previous read (perception's own count).
    """

    stamp_s: float
    markers: np.ndarray
    seq: int
    dropped: int = 0

    @property
    def complete(self) -> bool:
        return bool(np.all(np.isfinite(self.markers)))


@dataclass
class PluginContext:
    """What a plugin may use when it is built.

    Attributes:
        model: the controller's rod model (deliberately not the true object).
        marker_s: (n_c,) arclengths of the markers / control points [m].
        arms: 2 (both ends held) or 1 (s = 0 clamped at ``base_pose``, the arm holds s = L).
        base_pose: pose of the s = 0 end when clamped (single arm), else None.
        rng: the run's seeded generator (plugins draw from it, never from global state).
        world: the simulated object shared by a simulating robot and perception (None on hardware).
        initial_poses: gripper poses at t = 0 for simulators; target: objective points (n_c, 3).
    """

    model: RodModel
    marker_s: np.ndarray
    arms: int
    rng: np.random.Generator
    base_pose: Pose | None = None
    world: Any = None
    initial_poses: list[Pose] | None = None
    target: np.ndarray | None = None
    dt_s: float = 0.01


@dataclass
class JacobianResult:
    """A deformation Jacobian at Γ0.

    Attributes:
        J: (3 n_c, 12) ∂p_c/∂Γ0 in physical units (columns p0 [m], θ0 [rad], n0 [N], m0 [N m]); masked
           columns are zero.
        scale: (12,) characteristic scales of the columns (L, 1 rad, EI/L^2, EI/L); J * scale is
           dimensionless-per-column and is what the damped pseudo-inverse works on.
        mask: (12,) bool, the columns that may move.
        points: (n_c, 3) control-point positions of the model at Γ0 [m].
        end_pose: the model's s = L pose at Γ0.
        J_end: (6, 12) derivative of the s = L pose (position [m], world-frame rotation vector [rad])
           with respect to Γ0, or None if the plugin does not provide it (the ``kinematic`` estimator
           needs it).
    """

    J: np.ndarray
    scale: np.ndarray
    mask: np.ndarray
    points: np.ndarray
    end_pose: Pose
    J_end: np.ndarray | None = None


@dataclass
class EstimatorInput:
    """What an estimator sees each cycle.

    Attributes:
        frame: the current perception frame; error: (3 n_c,) p_obj - p_mes [m].
        grippers: current gripper poses (index 0 holds s = 0 when two arms, else the single arm holds
            s = L); previous: Γ̂0 of the previous cycle (None at t = 0); commanded: Γ0,k+1 of the previous
            cycle; pinv: the previous cycle's K J^† in physical units (12, 3 n_c) or None.
    """

    frame: Frame
    error: np.ndarray
    grippers: list[Pose]
    previous: Gamma0 | None = None
    commanded: Gamma0 | None = None
    step: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Perception(Protocol):
    """Marker positions on the object at the control points' arclengths."""

    Config: ClassVar[type]

    def read(self, now_s: float) -> Frame:
        """The newest frame available at time ``now_s`` (never blocks longer than one frame period)."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Estimator(Protocol):
    """Γ̂0 from the sensors."""

    Config: ClassVar[type]

    def initialize(self, data: EstimatorInput) -> Gamma0:
        """Γ̂0 at t = 0 (no previous estimate)."""
        ...

    def update(self, data: EstimatorInput) -> Gamma0:
        """Γ̂0,k from Γ̂0,k-1, the previous Jacobian step and the current frame."""
        ...


@runtime_checkable
class Jacobian(Protocol):
    """The deformation Jacobian at Γ0 for the planned control points."""

    Config: ClassVar[type]

    def compute(self, model: RodModel, gamma0: Gamma0, plan: PointPlan) -> JacobianResult: ...


@runtime_checkable
class Robot(Protocol):
    """The arms. ``grippers()`` lists the driven ends: [s = 0, s = L] with two arms, [s = L] with one."""

    Config: ClassVar[type]

    def grippers(self) -> list[Pose]: ...

    def command(self, twists: np.ndarray, dt_s: float) -> None:
        """Apply twists (n_arms, 6) = (v, ω) [m/s, rad/s], world frame, for ``dt_s`` seconds."""
        ...

    def hold(self) -> None:
        """Zero velocity now (a paused or held cycle)."""
        ...

    def stop(self) -> None:
        """Safe stop: decelerate to rest and stay there."""
        ...

    def wrenches(self) -> np.ndarray | None:
        """(n_arms, 6) force [N] and moment [N m] the object exerts on each gripper, or None."""
        ...

    def close(self) -> None: ...
