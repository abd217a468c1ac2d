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
    from collections.abc import Callable

    from dloctl.rod import Gamma0, RodModel
    from dloctl.rod.ivp import PointPlan

__all__ = [
    "GROUPS",
    "Pose",
    "Frame",
    "PluginContext",
    "SimulationTruth",
    "DescribingEstimator",
    "JacobianResult",
    "EquilibriumShape",
    "EstimatorInput",
    "Perception",
    "FrameWaiting",
    "Estimator",
    "Jacobian",
    "ObservingJacobian",
    "ParameterDirections",
    "ParameterColumns",
    "SensitivityEstimator",
    "SensitivityJacobian",
    "Robot",
    "AdaptingEstimator",
    "RestartingEstimator",
    "RestingRobot",
    "SimulatedWorld",
    "SimulatingRobot",
    "ReportingRobot",
    "GROUP_PROTOCOLS",
    "protocol_members",
    "missing_members",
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
        latency_s: the sensor's own latency of this frame (e.g. camera exposure to receipt) [s], NaN if
            it does not measure one; the trace records it as ``frame_latency_ms``.
        frame_number: the sensor's own number of this frame (Motive's frame number), -1 if it has none;
            the trace records it, so a frame can be followed from the sensor's stamps to the command.
    """

    stamp_s: float
    markers: np.ndarray
    seq: int
    dropped: int = 0
    latency_s: float = float("nan")
    frame_number: int = -1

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
        initial_poses: gripper poses at t = 0 for simulators; with a real robot, set to its gripper poses
            when it has opened (before perception opens); target: objective points (n_c, 3).
        dt_s: the control period [s].
        safety: the supervisor's limits (``dloctl.config.SafetyConfig``: ``max_speed_m_s``,
            ``max_angular_speed_rad_s``, ``max_accel_m_s2``, ``max_angular_accel_rad_s2``, ...), so that a
            robot can set them in its own controller too (they then hold even if the loop dies); None
            outside a trial.
        command_gap_s: the longest gap between two commands the loop's clock schedules [s]: ``dt_s`` on a
            paced clock, the deadline with ``clock=frame`` (a cycle waits for a frame up to
            ``DEADLINE_PERIODS`` x ``dt_s``); None: ``dt_s``. A robot that holds a command for a while
            (the franka plugin's watchdog) holds it at least this long.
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
    safety: Any = None
    command_gap_s: float | None = None


@dataclass(frozen=True, eq=False)
class ParameterDirections:
    """Model-parameter directions whose sensitivities an estimator asks the Jacobian's own pass to carry
    (:class:`SensitivityEstimator`, :class:`SensitivityJacobian`; docs/estimation.md, "Exact columns").

    Attributes:
        forcing: (nd, n_pieces, 9) ∂(Kse⁻¹ (3), Kbt⁻¹ (3), u* (3))/∂φ_j on each piece of the model the
            Jacobian is computed on (local frame), nd ≤ 12. Read only: an estimator may hand the same
            array out every cycle.
        initial: (12, nd) each direction's initial tangent (δp0 [m], δθ0 [rad], δn0 [N], δm0 [N m]), e.g.
            the wrench that grows with a stiffness factor.
    """

    forcing: np.ndarray
    initial: np.ndarray


@dataclass(frozen=True, eq=False)
class ParameterColumns:
    """The sensitivities of :class:`ParameterDirections` ``directions`` at the Jacobian's Γ0 and model:
    ``J`` (3 n_c, nd) ∂p_c/∂φ at the points of ``plan`` (the PointPlan the Jacobian was computed for), in
    its order, ``J_end`` (6, nd) ∂(p(L) [m], θ(L) [rad, world-frame rotation increment])/∂φ, unweighted."""

    directions: ParameterDirections
    J: np.ndarray
    J_end: np.ndarray
    plan: Any = None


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
        J_model: the model's own J when ``J`` carries another map — a correction learned from the measured
           motion (:class:`ObservingJacobian`), a measured or the simulated object's own map (the servo,
           ``jacobian=oracle``) — else None (``J`` is the model's); :attr:`model_J` is the model's either way.
        trust: factor in (0, 1] the loop applies to eq. (2)'s step (below 1: the plugin asks for small
           probing steps, e.g. when no Jacobian has predicted the recent motion).
        parameters: the model-parameter sensitivities an estimator asked for at the same Γ0 and model
           (:class:`SensitivityJacobian`), else None.
        shape_points: (k, 3) the model's positions at Γ0 at a further set of arclengths asked for with
           ``compute_with``'s ``shape`` (the loop's drawing of the whole rod for the trace) [m], else None.
    """

    J: np.ndarray
    scale: np.ndarray
    mask: np.ndarray
    points: np.ndarray
    end_pose: Pose
    J_end: np.ndarray | None = None
    J_model: np.ndarray | None = None
    trust: float = 1.0
    parameters: ParameterColumns | None = None
    shape_points: np.ndarray | None = None

    @property
    def model_J(self) -> np.ndarray:
        """The model's own J: ``J_model`` where ``J`` carries another map, else ``J``."""
        return self.J if self.J_model is None else self.J_model


@dataclass
class EstimatorInput:
    """What an estimator sees each cycle.

    Attributes:
        frame: the current perception frame; error: (3 n_c,) p_obj - p_mes [m] (world frame).
        grippers: current gripper poses (index 0 holds s = 0 when two arms, else the single arm holds
            s = L); previous: Γ̂0 of the previous cycle (None at t = 0); commanded: Γ0,k+1 of the previous
            cycle (None at t = 0).
        step: (12,) the previous cycle's gain-scaled pseudo-inverse applied to this cycle's error,
            (K J^†)_{k-1} ε_k, in Γ0's physical units (p0 [m], θ0 [rad], n0 [N], m0 [N m]): the step
            eq. (2) would take from ``previous`` on the previous Jacobian (without the null-space term, fold
            guard or trust region); None before the first step.
        extra: plugin-specific data (nothing in the core writes it).
        wrenches: (n_arms, 6) what ``Robot.wrenches()`` read at the same instant as ``grippers`` (force [N]
            and moment [N m] the object exerts on each gripper, world frame), None if it measures none.
        jacobian: the Jacobian the loop computed last cycle (at the Γ̂0 it then estimated, ``previous``),
            None before the first one.
    """

    frame: Frame
    error: np.ndarray
    grippers: list[Pose]
    previous: Gamma0 | None = None
    commanded: Gamma0 | None = None
    step: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    wrenches: np.ndarray | None = None
    jacobian: JacobianResult | None = None


@runtime_checkable
class Perception(Protocol):
    """Marker positions on the object at the control points' arclengths.

    Lifecycle: constructed from its Config without I/O; :meth:`open` connects (a vendor SDK is
    imported there) and may raise :class:`~dloctl.errors.HardwareError`; :meth:`close` releases and
    never raises. Time: ``now_s`` is the loop's clock (:mod:`dloctl.loop.progress`); a frame's ``stamp_s``
    is its capture time on that same clock, so ``now_s - stamp_s`` is the frame's age.
    """

    Config: ClassVar[type]

    def open(self) -> None:
        """Connect to the sensor. Raises HardwareError (unreachable, refused, wrong protocol)."""
        ...

    def read(self, now_s: float) -> Frame:
        """The newest frame available at ``now_s``. Never blocks longer than one frame period (a
        hardware plugin returns its newest received frame at once); an unchanged ``seq`` means no new
        frame. Raises HardwareError only for a fault that makes further frames impossible."""
        ...

    def close(self) -> None:
        """Release the sensor (idempotent, never raises)."""
        ...


@runtime_checkable
class FrameWaiting(Perception, Protocol):
    """A perception that can say when its next frame has arrived: what ``clock=frame`` paces the loop on
    (:class:`dloctl.loop.progress.LoopClock`). Checked once with ``isinstance`` when the trial is built;
    ``clock=frame`` with a perception that is not one is refused before anything connects."""

    def wait_frame(self, timeout_s: float) -> bool:
        """Block until a frame newer than the one the last :meth:`read` returned is available, or for at
        most ``timeout_s`` [s] of wall time (0 or less: do not block). True: a new frame is there (the
        next ``read`` returns it); False: none arrived in time. Called on the loop's thread only; never
        raises (a fault surfaces in the next ``read``)."""
        ...


@runtime_checkable
class Estimator(Protocol):
    """Γ̂0 from the sensors. Pure computation: no I/O, no blocking. May raise DloctlError when no
    estimate exists (the trial then ends with that reason)."""

    Config: ClassVar[type]

    def initialize(self, data: EstimatorInput) -> Gamma0:
        """Γ̂0 at t = 0 (no previous estimate)."""
        ...

    def update(self, data: EstimatorInput) -> Gamma0:
        """Γ̂0,k from Γ̂0,k-1, the previous Jacobian step and the current frame."""
        ...


@runtime_checkable
class AdaptingEstimator(Estimator, Protocol):
    """An estimator that also adapts the model: the loop integrates and differentiates with
    ``model`` (a RodModel, the configured one scaled) and records ``stiffness_scale`` (the factor on the
    configured bending/torsion stiffness; NaN if it adapts something else)."""

    model: RodModel
    stiffness_scale: float


@runtime_checkable
class DescribingEstimator(Estimator, Protocol):
    """An estimator that says what it found beyond Γ̂0: ``take_events()`` what it noticed since the last
    call (a slip, a restart; "" for nothing; the trace's event column), ``model_unknowns()`` its
    estimated model parameters (JSON-serialisable; summary.json's ``estimated_model``)."""

    def take_events(self) -> str: ...

    def model_unknowns(self) -> dict[str, Any]: ...


@runtime_checkable
class RestartingEstimator(Estimator, Protocol):
    """An estimator whose ``update`` (or ``initialize`` after a reset) may start a fresh search that takes
    far longer than a control period (the t = 0 search again: hundreds of ms). The loop sets
    ``on_restart`` when its cycles start (None: nobody to tell); the estimator calls it with no arguments
    just before such a search. On a wall clock the loop holds the arms there, at rest before the search
    (``controller.restart_hold``), and the next command ramps up from rest. What the hook raises (a robot
    fault: HardwareError) must propagate; the loop raises it again after ``update`` in any case."""

    on_restart: Callable[[], None] | None


@runtime_checkable
class Jacobian(Protocol):
    """The deformation Jacobian at Γ0 for the planned control points. Pure computation.

    ``mask``: (12,) bool, the Γ0 components the Jacobian lets move (False columns are zero); the fold
    guard and the loop use it. A plugin that can provide ``JacobianResult.J_end`` (the s = L pose's
    derivative) should: the fold margin, the trust region and tangent targets need it."""

    Config: ClassVar[type]
    mask: np.ndarray

    def compute(self, model: RodModel, gamma0: Gamma0, plan: PointPlan) -> JacobianResult: ...


@runtime_checkable
class SensitivityEstimator(Estimator, Protocol):
    """An estimator whose next update reads model-parameter columns at the Γ̂0 it just estimated (the
    ``fit`` estimator's exact columns). After each estimate the loop asks it for the directions, hands
    them to a :class:`SensitivityJacobian` (the Jacobian's pass carries them) and passes that
    Jacobian back as the next cycle's ``EstimatorInput.jacobian``. The estimator must check that the
    columns it receives are for its own directions, Γ0, model and points (``ParameterColumns.plan``),
    and compute them itself otherwise."""

    def parameter_directions(self, model: RodModel, gamma0: Gamma0) -> ParameterDirections | None:
        """The directions to carry at (``model``, ``gamma0``), None for none this cycle."""
        ...


@runtime_checkable
class SensitivityJacobian(Jacobian, Protocol):
    """A Jacobian that can integrate model-parameter sensitivities in its own pass."""

    def compute_with(self, model: RodModel, gamma0: Gamma0, plan: PointPlan, directions: ParameterDirections,
                     shape: PointPlan | None = None) -> JacobianResult:
        """:meth:`Jacobian.compute`, with ``parameters`` the sensitivities to ``directions``; with ``shape``
        also ``shape_points``, the model's positions at its points (:func:`dloctl.rod.ivp.positions_at`'s
        numbers: the loop draws the whole rod from them instead of integrating once more). The loop always
        passes ``shape`` (None outside a shape step)."""
        ...


@runtime_checkable
class ObservingJacobian(Jacobian, Protocol):
    """A Jacobian that learns from the object's measured response. The loop calls ``observe`` once per
    cycle with a complete frame, before that cycle's shape step (the gripper poses and markers read
    together, and the Jacobian it stepped with last, None before the first); ``status()`` is recorded
    in the trace's ``jacobian_status`` (JSON-serialisable, cheap) and ``take_events()`` in its event."""

    def observe(self, grippers: list[Pose], markers: np.ndarray, jac: JacobianResult | None) -> None: ...

    def status(self) -> dict[str, Any]: ...

    def take_events(self) -> str: ...


@runtime_checkable
class Robot(Protocol):
    """The arms. ``grippers()`` lists the driven ends: [s = 0, s = L] with two arms, [s = L] with one.

    Lifecycle: constructed without I/O; :meth:`open` connects (SDK imported there; raises
    HardwareError); :meth:`close` releases (idempotent, never raises). :meth:`stop` is idempotent and
    must work whatever state the robot is in. Watchdog: a robot must come to rest by itself when no
    :meth:`command` arrives for its documented watchdog period (e.g. the franka plugin's: 1.2 command gaps, then a brake), so a loop that
    dies cannot leave an arm moving. :meth:`command` and :meth:`grippers` raise HardwareError on a
    fault (reflex, lost connection): the loop then stops every arm and ends the trial ``safety_stop``.
    """

    Config: ClassVar[type]

    def open(self) -> None:
        """Connect to the arms. Raises HardwareError."""
        ...

    def grippers(self) -> list[Pose]:
        """Current gripper poses, world frame (never blocks longer than one control period)."""
        ...

    def command(self, twists: np.ndarray, dt_s: float) -> None:
        """Apply twists (n_arms, 6) = (v, ω) [m/s, rad/s], world frame, for ``dt_s`` seconds. The twists
        have passed the safety supervisor; a robot may only make them smaller. Non-blocking."""
        ...

    def hold(self) -> None:
        """Zero velocity now (a paused or held cycle)."""
        ...

    def stop(self) -> None:
        """Safe stop: decelerate to rest and stay there (idempotent)."""
        ...

    def wrenches(self) -> np.ndarray | None:
        """(n_arms, 6) force [N] and moment [N m] the object exerts on each gripper, world frame, or
        None when the robot cannot measure them."""
        ...

    def close(self) -> None:
        """Release the arms (idempotent, never raises)."""
        ...


class EquilibriumShape(Protocol):
    """An equilibrium of the simulated object as the core reads it (world frame, SI): ``p`` (k, 3) its
    points [m] from s = 0 to s = L (the same k for every shape of one object: the Cosserat rod's grid
    nodes, the discrete rod's clamp points and nodes, a recording's nodes); ``stable`` the stability
    verdict (False: an unstable equilibrium the real object would snap away from; None: not checked).
    ``dloctl.rod.ivp.RodShape``, ``sim_rod``/``der_rod``'s shapes and ``replay``'s recorded one have both."""

    @property
    def p(self) -> np.ndarray: ...

    @property
    def stable(self) -> bool | None: ...


@runtime_checkable
class SimulatedWorld(Protocol):
    """The simulated object a simulating robot moves (world frame, SI). ``shape`` is the current
    equilibrium (None before placement), ``marker_s`` the markers' true arclengths [m] (a simulated
    model error may put them off the configured ones), ``snaps`` the count of snap-throughs so far. ``equilibrium`` may raise ConvergenceError."""

    marker_s: np.ndarray
    snaps: int

    @property
    def shape(self) -> EquilibriumShape | None:
        """The current equilibrium; None before the object is placed."""
        ...

    def markers(self) -> np.ndarray:
        """(n_c, 3) true marker positions [m]."""
        ...

    def end_poses(self, grippers: list[Pose]) -> tuple[Pose, Pose]:
        """(s = 0 pose, s = L pose) of the object held by ``grippers`` (the clamp for s = 0 with one arm)."""
        ...

    def equilibrium(self, start: Pose, end: Pose, guess: Any = None) -> EquilibriumShape:
        """The object's stable equilibrium between two end poses, warm-started from ``guess`` (a shape of
        this world's own type) or from scratch with None."""
        ...


@runtime_checkable
class SimulatingRobot(Robot, Protocol):
    """A robot that simulates the object too: the loop may ``place`` its grippers (random initial
    shapes, attainable random targets) and the ``sim`` perception reads ``world``. Under ``clock=sim``
    each ``command`` advances the simulation by ``dt_s``; under ``clock=realtime`` by the wall time the
    loop passes."""

    world: SimulatedWorld

    def place(self, poses: list[Pose]) -> None:
        """Put the grippers at ``poses`` and settle the object there (raises ConfigError if impossible)."""
        ...


@runtime_checkable
class RestingRobot(Robot, Protocol):
    """A robot that can say when its arms have come to rest: the loop holds them there before work that
    takes far longer than a control period (an estimator's fresh search, :class:`RestartingEstimator`),
    so that no motion runs on the last command while nothing new is sent."""

    def hold_until_rest(self, timeout_s: float) -> bool:
        """Zero velocity now (as :meth:`Robot.hold`), then wait up to ``timeout_s`` [s] until every arm's
        motion has ended. Returns True at rest, False at the timeout. Raises HardwareError on a fault."""
        ...


@runtime_checkable
class ReportingRobot(Robot, Protocol):
    """A robot with a status worth recording each cycle (the trace's ``robot_status``): e.g. a Franka's
    ``control_command_success_rate`` per arm, its own clock and warnings. JSON-serialisable, cheap."""

    def status(self) -> dict[str, Any]: ...


@runtime_checkable
class SimulationTruth(Protocol):
    """A simulating robot that can say how its true object differs from the configured one (the realized
    model errors: marker arclengths, length, grasp offsets...). JSON-serialisable; setup.json's
    ``object_truth``, for analysis only (the controller never reads it)."""

    def truth(self) -> dict[str, Any]: ...


GROUP_PROTOCOLS: dict[str, type] = {"perception": Perception, "estimator": Estimator, "jacobian": Jacobian, "robot": Robot}


def protocol_members(proto: type) -> list[str]:
    """The members a plugin must have to satisfy ``proto`` (methods and annotated attributes, its bases' included)."""
    names: list[str] = []
    for cls in reversed(proto.__mro__):
        if cls in (object, Protocol) or not getattr(cls, "_is_protocol", False):
            continue
        for name in [*getattr(cls, "__annotations__", {}), *vars(cls)]:
            if not name.startswith("_") and name not in names:
                names.append(name)
    return names


def missing_members(obj: Any, proto: type) -> list[str]:
    """Members of ``proto`` that ``obj`` lacks (empty: it satisfies the protocol)."""
    return [name for name in protocol_members(proto) if not hasattr(obj, name)]
