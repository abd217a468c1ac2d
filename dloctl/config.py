"""Structured schemas of the core config groups (object, task, controller) and of the top-level run.

They are stored in Hydra's ConfigStore (``*_schema``) and referenced from the YAML defaults lists, so
every YAML file is type-checked against them. Plugin groups (perception, estimator, jacobian, robot)
carry only ``name`` and free-form ``params``: the registry validates ``params`` against the chosen
plugin's own Config dataclass.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np
from omegaconf import MISSING

from dloctl.errors import ConfigError
from dloctl.validation import SAFE_NAME, check_dataclass, check_value, spec

if TYPE_CHECKING:
    from dloctl.rod import RodModel

__all__ = [
    "ObjectConfig",
    "TaskConfig",
    "ControllerConfig",
    "SafetyConfig",
    "DivergenceConfig",
    "ServoConfig",
    "ResponseConfig",
    "ServoLaw",
    "PluginChoice",
    "VizConfig",
    "VizKind",
    "RunConfig",
    "register_schemas",
    "build_model",
    "validate_task",
    "validate_controller",
    "validate_run",
    "validate_core",
    "validate_robot_choice",
    "REQUIRED_PARAMS",
    "compose_config",
    "CONF_PACKAGE",
]

CONF_PACKAGE = "dloctl_conf"  # the installed package holding conf/


class Section(StrEnum):
    """Cross-section of the object: radius, width x height, or explicit stiffnesses."""

    circular = "circular"
    rectangular = "rectangular"
    stiffness = "stiffness"


class TargetKind(StrEnum):
    random = "random"
    points = "points"
    file = "file"


class InitialKind(StrEnum):
    random = "random"
    poses = "poses"
    current = "current"


class T0Search(StrEnum):
    """Where the estimator's t = 0 search (Γ̂0 from nothing: many shooting solves) runs."""

    auto = "auto"  # before the loop for a real-time or frame-paced trial, in cycle 0 for a simulated one
    before_loop = "before_loop"  # on the frame read before the loop (ShapeStep.prepare): cycle 0 is an ordinary update
    in_loop = "in_loop"  # in cycle 0, on cycle 0's frame


class RestartHold(StrEnum):
    """Whether the loop holds the arms at rest while an estimator runs a fresh search mid-trial
    (``contracts.RestartingEstimator``: a restart, a re-estimation after a reset; hundreds of ms)."""

    auto = "auto"  # on a wall clock (realtime, frame); not in simulation (clock=sim), whose time stands still meanwhile
    always = "always"  # also under clock=sim (a replay of a wall-clock recording does this)
    never = "never"  # only under clock=sim: on a wall clock the last command would run on while nothing is sent


class EndTargets(StrEnum):
    tangent = "tangent"
    integrated = "integrated"
    absolute = "absolute"  # Algorithm 1 literally: the end poses of the IVP of Γ0,k+1 themselves


class ClockKind(StrEnum):
    """The loop's time base (dloctl.loop.progress): ``sim`` advances dt_s per cycle (needs a simulating
    robot), ``realtime`` paces the loop at dt_s on the monotonic clock, ``frame`` starts a cycle when the
    perception's next frame arrives (never sooner than dt_s after the previous cycle, at the latest a
    deadline of 2 dt_s after it; needs a perception that signals its frames, ``FrameWaiting``: set dt_s
    to at most the frame period), ``auto`` picks ``sim`` with a simulating robot and ``realtime``
    otherwise."""

    auto = "auto"
    sim = "sim"
    realtime = "realtime"
    frame = "frame"


class UiKind(StrEnum):
    console = "console"
    tui = "tui"
    none = "none"


class RecordKind(StrEnum):
    """Recording the run as a ROS bag in its run directory (:mod:`dloctl.bag`): ``mcap`` (rosbag2,
    MCAP storage), ``sqlite3`` (rosbag2, SQLite), ``rosbag1`` (a ROS 1 .bag), ``none``; ``auto`` (the
    default) is ``mcap`` under ``clock=realtime`` outside sweeps and ``none`` otherwise."""

    auto = "auto"
    mcap = "mcap"
    sqlite3 = "sqlite3"
    rosbag1 = "rosbag1"
    none = "none"


class VizKind(StrEnum):
    """A live viewer of the run (:mod:`dloctl.viz`): ``foxglove`` serves the scene and the numbers on a
    Foxglove WebSocket server while the trial runs; ``none`` (the default) serves nothing."""

    none = "none"
    foxglove = "foxglove"


NAME = SAFE_NAME.pattern
NAME_RULE = "a name of 1-64 letters, digits, '_', '-' or '.', not starting with '.' (it names the run directory)"
MAX_SEGMENTS = 1000  # integration grid: 203 ns per segment per IVP; beyond this the loop stops being real-time
MAX_MARKERS = 100
MAX_SEED = 2**32 - 1  # numpy's SeedSequence accepts any non-negative int; 32 bits keep seeds printable
DAY_S = 86400.0
# Hard ceilings of the safety limits: no configuration can raise a limit above these (a Franka arm's
# own Cartesian limits are 1.7 m/s, 2.5 rad/s, 13 m/s^2, 25 rad/s^2; a cable cell needs far less).
SAFETY_CEILINGS = {"max_speed_m_s": 1.0, "max_angular_speed_rad_s": 2.5, "max_accel_m_s2": 13.0, "max_angular_accel_rad_s2": 25.0}


@dataclass
class ObjectConfig:
    """A deformable linear object, as the controller models it. SI units.

    ``section`` is ``circular`` (radius), ``rectangular`` (width x height) or ``stiffness`` (explicit
    EI / GJ / EA / GA and linear density for composite cables whose stiffness is measured).
    """

    name: str = spec("object", pattern=NAME, why=NAME_RULE)
    description: str = ""
    length: float = spec(0.5, gt=0, le=10.0, unit="m")
    section: Section = Section.circular
    radius: float = spec(0.005, gt=0, le=1.0, unit="m")
    width: float = spec(0.01, gt=0, le=1.0, unit="m")
    height: float = spec(0.01, gt=0, le=1.0, unit="m")
    youngs_modulus: float = spec(1e6, gt=0, le=1e13, unit="Pa")
    poisson_ratio: float = spec(0.5, gt=-1.0, le=0.5)
    density: float = spec(1000.0, gt=0, le=1e5, unit="kg/m^3")
    # section=stiffness: [EIx, EIy] [N m^2] (one value: isotropic)
    bending_stiffness: list[float] = spec([], gt=0, le=1e9, max_length=2, unit="N m^2")
    torsional_stiffness: float = spec(0.0, ge=0, le=1e9, unit="N m^2", why="GJ; section=stiffness")
    axial_stiffness: float = spec(0.0, ge=0, le=1e12, unit="N", why="EA; section=stiffness")
    shear_stiffness: float = spec(0.0, ge=0, le=1e12, unit="N", why="GA; section=stiffness, 0: from EA")
    linear_density: float = spec(0.0, ge=0, le=1e3, unit="kg/m", why="section=stiffness")
    gravity: list[float] = spec([0.0, 0.0, -9.81], ge=-100.0, le=100.0, length=3, unit="m/s^2")
    n_segments: int = spec(100, ge=4, le=MAX_SEGMENTS, why="integration grid segments")
    markers: list[float] = spec([0.125, 0.25, 0.375], ge=0, le=10.0, min_length=1, max_length=MAX_MARKERS, unit="m",
                                why="arclengths in [0, length], increasing")


@dataclass
class WorkspaceConfig:
    """Random poses of the grasped ends (seeded). Initial: base near ``base_position``, far end at a
    distance ``separation`` x L along a direction within ``direction_spread_rad`` of +x, orientations
    within ``tilt_rad`` of the nominal (tangent along the separation). Target: see below."""

    base_position: list[float] = spec([0.0, 0.0, 0.0], ge=-10.0, le=10.0, length=3, unit="m")
    base_jitter_m: float = spec(0.03, ge=0, le=1.0, unit="m")
    separation: list[float] = spec([0.6, 0.85], gt=0, lt=1.0, length=2, ordered=True, why="[lo, hi] fractions of L")
    direction_spread_rad: float = spec(0.35, ge=0, le=math.pi, unit="rad")
    tilt_rad: float = spec(0.5, ge=0, le=math.pi, unit="rad")
    # Targets: each gripper moved from its initial pose by a random translation of length in
    # target_translation_m and a random rotation up to target_rotation_rad (the object is then carried
    # there, so the target is attainable). Gives initial errors like the paper's (~50-200 mm).
    target_translation_m: list[float] = spec([0.03, 0.12], ge=0, le=1.0, length=2, ordered=True, unit="m")
    target_rotation_rad: float = spec(0.4, ge=0, le=math.pi, unit="rad")
    max_separation: float = spec(0.9, gt=0, le=1.0, why="fraction of L")


@dataclass
class TaskConfig:
    """The shape-control task.

    ``arms``: 2 (bi-arm) or 1 (s = 0 clamped at ``base_pose``). ``target``: ``random`` (an attainable
    shape: the true object's equilibrium under random gripper poses; simulation only), ``points``
    (``target_points``, one per marker) or ``file`` (``target_file``, a ``dloctl.target/1`` JSON file:
    :mod:`dloctl.targets`). ``initial``: ``random`` (seeded; simulation only), ``poses``
    (``initial_poses``: a simulated object is placed there; real arms are driven there slowly under the
    supervisor before the loop starts) or ``current`` (start where the arms are; hardware).
    """

    name: str = spec("biarm", pattern=NAME, why=NAME_RULE)
    arms: int = spec(2, ge=1, le=2, why="2: bi-arm, 1: s = 0 clamped at base_pose")
    target: TargetKind = TargetKind.random
    target_points: list[Any] = field(default_factory=list)  # [[x, y, z], ...] [m]; checked by validate_task
    target_file: str = ""  # task.target=file: path of a dloctl.target/1 JSON file
    initial: InitialKind = InitialKind.random
    initial_poses: list[Any] = field(default_factory=list)  # per arm: x y z rx ry rz (rotvec); checked by validate_task
    base_pose: list[float] = spec([0.0, 0.0, 0.0, 0.0, 1.5707963267948966, 0.0], ge=-10.0, le=10.0, length=6,
                                  why="x y z [m] and a rotation vector [rad]")
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    tolerance_mm: float = spec(1.0, gt=0, le=1000.0, unit="mm")
    window: int = spec(10, ge=1, le=100000, why="iterations the mean error must stay below tolerance")
    # with the null-space step on (controller.shape_gain > 0) and the target's end poses known, a trial
    # converges once the markers have and the grippers' positions are this close to those poses' (or that
    # distance has stalled for stall_s; orientations are not judged): the rest of the shape follows the
    # ends (README, "The whole shape")
    end_tolerance_mm: float = spec(2.0, gt=0, le=1000.0, unit="mm", why="the grippers' distance to the target's end poses to converge (shape_gain > 0)")
    timeout_s: float = spec(30.0, gt=0, le=DAY_S, unit="s", why="simulated (or wall) seconds")
    max_iterations: int = spec(5000, ge=1, le=100_000_000)
    stall_s: float = spec(5.0, gt=0, le=DAY_S, unit="s", why="stop when the mean error has not improved by stall_ratio for this long")
    stall_ratio: float = spec(0.02, ge=0, lt=1.0)
    # a trial that ends not converged (timeout, iteration limit, stall) more than return_margin_mm above the
    # best mean error it reached first drives the arms back to the gripper poses of that best error (through
    # the supervisor, at most return_timeout_s): it ends near its best shape, not where it ran away to
    return_to_best: bool = False
    # the estimator's t = 0 search: before the loop on a wall clock (auto, the default: cycle 0 fits its
    # period), in cycle 0 on the simulated one; a wall clock starts after it (docs/franka.md, "First cycle");
    # `dloctl replay` sets it as the recording had it
    t0_search: T0Search = T0Search.auto
    return_margin_mm: float = spec(1.0, gt=0, le=1000.0, unit="mm", why="how far above its best error a not-converged trial returns to the best poses")
    return_timeout_s: float = spec(10.0, gt=0, le=600.0, unit="s", why="longest the return to the best poses may take")
    min_initial_error_mm: float = spec(20.0, ge=0, le=10000.0, unit="mm", why="random tasks: resample targets closer than this")
    # task.initial=poses on real arms: the approach before the loop, at this fraction of the safety
    # speed limits, ends within approach_tolerance_m / 10x that in rad, or fails after approach_timeout_s
    approach_speed_fraction: float = spec(0.25, gt=0, le=1.0)
    approach_tolerance_m: float = spec(0.001, gt=0, le=0.1, unit="m")
    approach_timeout_s: float = spec(60.0, gt=0, le=3600.0, unit="s")


@dataclass
class SafetyConfig:
    """Limits the supervisor enforces between the law and every robot. Every limit is finite and
    positive and at most its ceiling in :data:`SAFETY_CEILINGS`; nothing can switch one off."""

    max_speed_m_s: float = spec(0.10, gt=0, le=SAFETY_CEILINGS["max_speed_m_s"], unit="m/s")
    max_angular_speed_rad_s: float = spec(0.6, gt=0, le=SAFETY_CEILINGS["max_angular_speed_rad_s"], unit="rad/s")
    max_accel_m_s2: float = spec(1.0, gt=0, le=SAFETY_CEILINGS["max_accel_m_s2"], unit="m/s^2")
    max_angular_accel_rad_s2: float = spec(6.0, gt=0, le=SAFETY_CEILINGS["max_angular_accel_rad_s2"], unit="rad/s^2")
    workspace_min: list[float] = spec([-1.0, -1.0, -1.0], ge=-10.0, le=10.0, length=3, unit="m")
    workspace_max: list[float] = spec([1.5, 1.0, 1.0], ge=-10.0, le=10.0, length=3, unit="m")
    # grippers never farther apart than L (1 - margin)
    separation_margin: float = spec(0.02, ge=0, lt=1.0, why="grippers never farther apart than L (1 - margin)")
    # stop when the force/moment block's smallest singular value falls below
    sigma_min: float = spec(1e-6, gt=0, le=1.0, why="stability stop threshold on the scaled singular value")
    stale_timeout_s: float = spec(0.5, gt=0, le=10.0, unit="s", why="stop when no new perception frame arrives for this long")


@dataclass
class DivergenceConfig:
    """The divergence guard (:class:`dloctl.loop.progress.DivergenceGuard`): when the mean error rises
    above ``best + margin_mm + margin_ratio * best`` or the predicted and measured motions oppose each
    other for ``cosine_cycles`` cycles, the loop slows down and re-estimates, then holds and
    re-estimates, then stops (``safety_stop``) if neither helped within ``recover_s`` each.

    Off by default: on the model-error case it was built for (steel cable, far 60 % three times stiffer,
    seeds 100-109) it ends diverging trials earlier and lower, but also stops three that would have
    recovered (docs/physics.md, "Divergence guard"). Turn it on where a runaway matters more than a
    lost trial (``controller.divergence.enabled=true``)."""

    enabled: bool = False
    margin_mm: float = spec(3.0, gt=0, le=1000.0, unit="mm", why="absolute part of the divergence line above the best error")
    margin_ratio: float = spec(0.1, ge=0, le=10.0, why="relative part of the divergence line (fraction of the best error)")
    cosine_below: float = spec(-0.2, ge=-1.0, le=0.0, why="a windowed cosine below this opposes the prediction")
    cosine_cycles: int = spec(25, ge=1, le=100000, why="measured cycles in a row of opposed motion that count as divergence")
    recover_s: float = spec(2.0, gt=0, le=3600.0, unit="s", why="time a reaction has to reduce the error before the next one")
    slow_factor: float = spec(0.5, gt=0, lt=1.0, why="gain multiplier per reaction level")
    hold_s: float = spec(0.5, ge=0, le=60.0, unit="s", why="how long the second reaction holds the arms")
    retreat: bool = False  # each reaction first drives the arms back to the gripper poses of the best error; the last ends the trial not_converged there
    max_retreats: int = spec(2, ge=0, le=100, why="retreats before the next divergence ends the trial (with retreat)")
    retreat_timeout_s: float = spec(10.0, gt=0, le=600.0, unit="s", why="longest a retreat may take before the loop goes on")


class ServoLaw(StrEnum):
    gamma = "gamma"  # eq. (2) on J = J_u G: the measured map through the model's end map, in Γ0 (the law's scaling, fold guard, trust region)
    gripper = "gripper"  # Δu = K J_u^† ε in the grippers' coordinates directly


@dataclass
class ServoConfig:
    """The measured-response servo (dloctl.control.servo, docs/robustness.md "The measured-response
    servo"): when the model's law makes no progress near the target, probe the object's Jacobian
    (each gripper coordinate moved by ±probe_m / ±probe_rad) and step with it."""

    enabled: bool = False
    law: ServoLaw = ServoLaw.gamma
    engage_mm: float = spec(30.0, gt=0, le=1e4, unit="mm", why="probing starts only below this mean marker error")
    leave_mm: float = spec(60.0, gt=0, le=1e4, unit="mm", why="above this the servo hands back to the model's law")
    window_s: float = spec(1.0, gt=0, le=3600.0, unit="s", why="the progress test's window of active time")
    min_progress: float = spec(0.2, gt=0, lt=1.0, why="share of itself the error must fall by within window_s")
    probe_m: float = spec(0.004, gt=0, le=0.05, unit="m", why="probe translation per axis")
    probe_rad: float = spec(0.04, gt=0, le=0.5, unit="rad", why="probe rotation per axis")
    probe_cycles: int = spec(8, ge=1, le=10000, why="cycles each probe pose is tracked before it is measured")
    max_probes: int = spec(4, ge=0, le=1000, why="probing rounds per trial")
    damping: float = spec(0.05, gt=0, le=10.0, why="of the pseudo-inverse, relative to the largest singular value")
    step_m: float = spec(0.002, gt=0, le=0.05, unit="m", why="largest gripper translation per cycle in servo mode")
    step_rad: float = spec(0.02, gt=0, le=0.5, unit="rad", why="largest gripper rotation per cycle in servo mode")
    update_m: float = spec(0.002, gt=0, le=0.1, unit="m", why="gripper motion between Broyden updates (rotations x L)")
    min_fold_margin: float = spec(0.005, ge=0, le=1.0, why="no probe while the model's fold margin is below this (a probe next to a fold snapped the object)")
    agree_below: float = spec(0.3, ge=0, le=100.0, why="a measured map within this relative distance of the model's hands back to the model's law")
    max_drift_mm_s: float = spec(1.0, gt=0, le=1e4, unit="mm/s", why="a probe whose markers drifted faster by themselves (slip, creep) is discarded")


@dataclass
class ResponseConfig:
    """The object's own map fitted over a sliding window of the loop's measured motion, with a dither
    on the targets (dloctl.control.response, docs/robustness.md "The object's map from the loop's own
    motion"): eq. (2) steps with it, the model's map its prior. On by default; the measured-response
    servo (``servo``) replaces the same map and needs it off."""

    enabled: bool = True
    window: int = spec(200, ge=2, le=100000, why="readings kept at most (cycles)")
    window_m: float = spec(0.02, gt=0, le=10.0, unit="m", why="readings farther than this from the current gripper pose are dropped (rotations x L)")
    min_samples: int = spec(20, ge=2, le=100000, why="readings before the first fit, and kept however far")
    noise_m: float = spec(0.0002, gt=0, le=0.05, unit="m", why="the markers' noise per axis, the scale of the model's prior")
    tau_min: float = spec(0.01, gt=0, le=100.0, why="smallest model-map error assumed (scaled, per entry): the prior's largest weight")
    noise_estimate: bool = False  # the noise level also from the readings' scatter about their own best linear map
    gate: float = spec(0.03, ge=0, le=100.0, why="τ below which the model's Jacobian is used unchanged (weight 0 to 1 from gate to 2 gate)")
    dither_ratio: float = spec(0.0, ge=0, le=1.0, why="dither amplitude per gripper axis, as a share of the mean marker error (0: no dither)")
    dither_min_m: float = spec(0.0002, ge=0, le=0.01, unit="m", why="smallest dither amplitude")
    dither_max_m: float = spec(0.002, ge=0, le=0.01, unit="m", why="largest dither amplitude")
    dither_rad_per_m: float = spec(1.5, ge=0, le=100.0, unit="rad/m", why="rotation dither per metre of translation dither")
    dither_share: float = spec(0.2, gt=0, le=1.0, why="of the supervisor's acceleration limits a dither move may use through eq. (3)")
    seed: int = spec(0, ge=0, le=2**31 - 1, why="of the dither's random signs")


@dataclass
class ControllerConfig:
    """Paper eqs. (2)-(3): Γ0,k+1 = Γ̂0,k + K J^† ε, then v_t = -K_t e_t, v_a = -K_a e_a."""

    gain: float = spec(0.05, gt=0, le=1.0, why="K per cycle, within [gain_min, gain_max]")
    gain_min: float = spec(0.01, gt=0, le=1.0)
    gain_max: float = spec(0.5, gt=0, le=1.0)
    gain_step: float = spec(0.01, gt=0, le=1.0)
    damping: float = spec(1e-3, gt=0, le=1e3, why="ε_d of the damped pseudo-inverse (scaled, dimensionless)")
    shape_gain: float = spec(0.0, ge=0, le=10.0, why="x K on the null-space step that brings the ends to the target's end poses "
                             "(only when those are known: simulated targets); 0: off")
    translation_gain: float = spec(20.0, gt=0, le=1000.0, unit="1/s", why="K_t; K_t dt_s <= 1")
    rotation_gain: float = spec(20.0, gt=0, le=1000.0, unit="1/s", why="K_a; K_a dt_s <= 1")
    dt_s: float = spec(0.01, ge=1e-4, le=1.0, unit="s", why="control period")
    # A new shape step (estimate, Jacobian, eq. 2) is taken once the grippers are this close to the
    # current targets; until then the cycle keeps tracking them (eq. 3). This is the paper's regime —
    # the arms reach each target within a control period — and it keeps the integrating estimator of
    # eq. (4) from winding up while the arms are speed-limited. 0 (default) disables the gate; use
    # e.g. 0.002 m / 0.02 rad with estimator=vision.
    settle_translation_m: float = spec(0.0, ge=0, le=1.0, unit="m", why="0 disables the settle gate")
    settle_rotation_rad: float = spec(0.0, ge=0, le=math.pi, unit="rad", why="0 disables the settle gate")
    settle_max_cycles: int = spec(10, ge=1, le=100000, why="... or after this many tracking cycles")
    # Trust region of eq. (2): the step K J^† ε is scaled down so that its linearised end-pose
    # increment (J_end ΔΓ0) is at most ``step_limit`` times the offset at which eq. (3) reaches the
    # speed limits (max_speed / K_t, max_angular_speed / K_a). The arms move along the chord to the
    # target pose; a short chord is the tangent the Jacobian predicts. 0 disables the limit.
    step_limit: float = spec(1.0, ge=0, le=1000.0, why="0 disables the trust region")
    # How eq. (2)'s step becomes gripper targets: "integrated" (the paper: integrate Γ0,k+1 and take
    # the s = L pose) or "tangent" (the linearised increment J_end ΔΓ0). Near a fold of the
    # equilibrium branch the end-pose map is ill-conditioned: the few-percent difference between the
    # chord and the tangent then moves the two ends out of the ratio the Jacobian assumed, and the
    # markers move against the prediction (measured: cosine -0.4 on a rubber band with an exact model).
    end_targets: EndTargets = EndTargets.tangent
    # Fold guard (dloctl.control.fold): below the margin ``fold_zone`` the step is bent so the margin
    # h = σ_min(scaled ∂end pose/∂(n0, m0)) decays at most by ``fold_rate`` of its distance to
    # ``fold_floor`` per cycle. fold_zone = 0 disables it.
    fold_zone: float = spec(0.005, ge=0, le=1.0, why="0 disables the fold barrier")
    fold_floor: float = spec(0.002, ge=0, le=1.0, why="<= fold_zone")
    fold_rate: float = spec(0.2, gt=0, le=1.0, why="fraction per cycle")
    # Null-space margin ascent (same module): below the margin ``fold_ascent_zone`` a component in the
    # null space of the marker Jacobian (3 dimensions for two arms and three markers: it moves no
    # marker to first order) is added so the margin changes by at least ``fold_ascent_rate`` x
    # (fold_ascent_zone - h) per cycle (0: does not fall), at most ``fold_ascent_cap`` x the step's own
    # size. It steers the approach around a fold before the barrier has to stop it (measured on the
    # rubber band: 31 -> 35 of 35 converged). It needs redundancy: with one arm and three markers
    # there is no null space and it does nothing. fold_ascent_zone = 0 disables it.
    fold_ascent_zone: float = spec(0.01, ge=0, le=1.0, why="a margin; 0 disables the ascent")
    fold_ascent_rate: float = spec(0.0, ge=0, le=1.0, why="a fraction per cycle")
    fold_ascent_cap: float = spec(1.0, gt=0, le=1000.0, why="a factor of the step's size")
    # ... released (for the rest of the trial, with end_targets reverting to "integrated") once it has
    # held the mean error from improving for this long; 0 never releases it
    fold_release_s: float = spec(2.5, ge=0, le=DAY_S, unit="s", why="0 never releases the guard")
    # A fresh search of the estimator mid-trial (its restart, the re-estimation after a divergence) takes
    # hundreds of ms: on a wall clock the arms are brought to rest before it (RestartHold) and the next
    # command ramps up from rest
    restart_hold: RestartHold = RestartHold.auto
    cosine_window: int = spec(10, ge=1, le=10000, why="iterations summed for the cosine-similarity metric")
    cosine_min_motion_mm: float = spec(3.0, ge=0, le=10000.0, unit="mm", why="below this measured motion the cosine is not defined")
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    divergence: DivergenceConfig = field(default_factory=DivergenceConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    response: ResponseConfig = field(default_factory=ResponseConfig)


# A host to listen on: an IPv4 or IPv6 address or a host name (letters, digits, '.', '-', ':'; no scheme,
# no port, no path). Whether it can be bound is checked when the server starts, before anything moves.
VIZ_HOST = r"[A-Za-z0-9][A-Za-z0-9.\-]{0,252}|\[?[0-9A-Fa-f:.]{2,45}\]?"


@dataclass
class VizConfig:
    """``viz``: the live viewer (``viz=foxglove`` is short for ``viz.kind=foxglove``). View only: no
    message from a viewer reaches the run. Docs: docs/foxglove.md."""

    kind: VizKind = VizKind.none
    host: str = spec("127.0.0.1", pattern=VIZ_HOST,
                     why="an IP address or host name to listen on, e.g. 127.0.0.1 (this machine only, the default) or 0.0.0.0 (every interface)")
    port: int = spec(8765, ge=0, le=65535, why="the TCP port of the viewer's WebSocket server; 0 picks a free one, printed at start")
    rate_hz: float = spec(30.0, gt=0, le=1000, unit="Hz",
                          why="the display rate: at most this many cycles per wall second are streamed, the others are counted as skipped")


@dataclass
class PluginChoice:
    """A plugin chosen by registered name, with its parameters (validated by the plugin's Config)."""

    name: str = MISSING
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunConfig:
    object: ObjectConfig = field(default_factory=ObjectConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    perception: PluginChoice = field(default_factory=PluginChoice)
    estimator: PluginChoice = field(default_factory=PluginChoice)
    jacobian: PluginChoice = field(default_factory=PluginChoice)
    robot: PluginChoice = field(default_factory=PluginChoice)
    seed: int = spec(0, ge=0, le=MAX_SEED, why="fixes the random target, initial shape and sensor noise")
    ui: UiKind = UiKind.console
    clock: ClockKind = ClockKind.auto
    record: RecordKind = RecordKind.auto  # a ROS bag of the run (auto: mcap under clock=realtime, none in simulation and sweeps)
    viz: VizConfig = field(default_factory=VizConfig)  # a live viewer: viz=foxglove (docs/foxglove.md)
    run_dir: str = ""  # filled by the CLI from Hydra's run dir


def register_schemas() -> None:
    """Store the schemas in Hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore  # Hydra only where configs are composed

    cs = ConfigStore.instance()
    if "run_schema.yaml" in cs.repo and "robot_schema.yaml" in cs.repo.get("robot", {}):
        return  # stored already in this process (each store re-converts the dataclass: ~0.1 s for all)
    cs.store(name="run_schema", node=RunConfig)
    cs.store(group="object", name="object_schema", node=ObjectConfig)
    cs.store(group="task", name="task_schema", node=TaskConfig)
    cs.store(group="controller", name="controller_schema", node=ControllerConfig)
    for group in ("perception", "estimator", "jacobian", "robot"):
        cs.store(group=group, name=f"{group}_schema", node=PluginChoice)


def build_model(obj: ObjectConfig) -> RodModel:
    """The controller's RodModel from an object config (ConfigError naming ``object.<key>`` and the value)."""
    from dloctl.errors import ParameterError

    try:
        return _build_model(obj)
    except ParameterError as err:
        raise ConfigError(f"object.{err}") from None


def _build_model(obj: ObjectConfig) -> RodModel:
    from dloctl.rod import RodModel  # numba: imported only when a model is built

    common: dict[str, Any] = {"gravity": tuple(obj.gravity), "n_segments": int(obj.n_segments)}
    if obj.section == "circular":
        return RodModel.circular(
            obj.length, obj.radius, obj.youngs_modulus, obj.poisson_ratio, obj.density, **common
        )
    if obj.section == "rectangular":
        return RodModel.rectangular(
            obj.length, obj.width, obj.height, obj.youngs_modulus, obj.poisson_ratio, obj.density, **common
        )
    if obj.section == "stiffness":
        return RodModel.from_stiffness(
            obj.length,
            bending_stiffness=list(obj.bending_stiffness) or [0.0],
            torsional_stiffness=obj.torsional_stiffness,
            axial_stiffness=obj.axial_stiffness,
            shear_stiffness=obj.shear_stiffness or None,
            linear_density=obj.linear_density,
            **common,
        )
    raise ConfigError(f"object.section must be circular, rectangular or stiffness, got {obj.section!r}")


def validate_controller(c: ControllerConfig) -> None:
    """Raise ConfigError naming the first bad controller option: every field's declared range, then
    the relations between fields."""
    check_dataclass(c, "controller")
    if not c.gain_min <= c.gain <= c.gain_max:
        raise ConfigError(
            f"controller.gain must lie in [gain_min, gain_max] = [{c.gain_min!r}, {c.gain_max!r}], got {c.gain!r}"
        )
    for key, k in (("translation_gain", c.translation_gain), ("rotation_gain", c.rotation_gain)):
        if k * c.dt_s > 1.0:
            raise ConfigError(
                f"controller.{key} x controller.dt_s must be <= 1 (a proportional step beyond the target "
                f"oscillates), got {k!r} x {c.dt_s!r}"
            )
    if c.response.dither_min_m > c.response.dither_max_m:
        raise ConfigError(f"controller.response.dither_min_m must be <= controller.response.dither_max_m "
                          f"({c.response.dither_max_m!r}), got {c.response.dither_min_m!r}")
    if c.response.min_samples > c.response.window:
        raise ConfigError(f"controller.response.min_samples must be <= controller.response.window "
                          f"({c.response.window!r}), got {c.response.min_samples!r}")
    if c.response.enabled and c.servo.enabled:
        raise ConfigError("controller.servo.enabled=true needs controller.response.enabled=false (both replace eq. (2)'s map; "
                          "the response map is on by default)")
    if c.servo.engage_mm > c.servo.leave_mm:
        raise ConfigError(
            f"controller.servo.engage_mm must be <= controller.servo.leave_mm ({c.servo.leave_mm!r}), got {c.servo.engage_mm!r}"
        )
    if c.fold_zone > 0 and c.fold_floor > c.fold_zone:
        raise ConfigError(
            f"controller.fold_floor must be <= controller.fold_zone ({c.fold_zone!r}), got {c.fold_floor!r}"
        )
    sc = c.safety
    for i, (lo, hi) in enumerate(zip(sc.workspace_min, sc.workspace_max, strict=True)):
        if not lo < hi:
            raise ConfigError(
                f"controller.safety.workspace_min[{i}] must be < controller.safety.workspace_max[{i}], got {lo!r} >= {hi!r}"
            )


def _check_points(pts: np.ndarray, s: np.ndarray, key: str) -> None:
    """Consecutive target points no farther apart than their markers along the object (attainable)."""
    for i in range(s.size - 1):
        d = float(np.linalg.norm(pts[i + 1] - pts[i]))
        if d > (s[i + 1] - s[i]) * (1 + 1e-9):
            raise ConfigError(
                f"{key}[{i}] and [{i + 1}] are {d:.4f} m apart but their markers only "
                f"{s[i + 1] - s[i]:.4f} m apart along the object: unattainable"
            )


def _declared(cls: type, name: str) -> Any:
    return next(f for f in dataclasses.fields(cls) if f.name == name).metadata["valid"]


def _float_array(value: Any, key: str, what: str) -> np.ndarray:
    """``value`` as a float array, or ConfigError (ragged or non-numeric lists)."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key} must be {what}, got {value!r}") from None


def validate_task(obj: ObjectConfig, task: TaskConfig) -> np.ndarray:
    """Check the object and task (declared ranges, markers, explicit objective points and poses) before
    anything moves; return the marker arclengths."""
    check_value("object.length", obj.length, _declared(ObjectConfig, "length"))  # the markers' range needs it
    s = np.asarray(obj.markers, dtype=float)
    if s.size == 0:
        raise ConfigError("object.markers is empty; give at least one marker arclength in [0, L]")
    for v in s.tolist():
        if not np.isfinite(v) or v < 0.0 or v > obj.length:
            raise ConfigError(f"object.markers: arclength {v!r} is outside [0, {obj.length}] (the object length)")
    if np.any(np.diff(s) <= 0):
        raise ConfigError(f"object.markers must increase strictly along the object, got {s.tolist()}")
    check_dataclass(obj, "object")
    check_dataclass(task, "task")
    if task.target == "file":
        from dloctl.targets import read_target

        clamp = np.asarray(task.base_pose[:3], dtype=float) if task.arms == 1 else None
        _check_points(read_target(task.target_file, obj.name, s, task.arms, clamp).points, s, f"task.target_file {task.target_file!r}: points")
    if task.target == "points":
        pts = _float_array(task.target_points, "task.target_points", "a list of [x, y, z] points, one per marker")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ConfigError(f"task.target_points must be a list of [x, y, z] points, got {task.target_points!r}")
        if pts.shape[0] < s.size:
            raise ConfigError(
                f"task.target_points has {pts.shape[0]} points but the object has {s.size} markers; give one per marker"
            )
        if pts.shape[0] > s.size:
            raise ConfigError(
                f"task.target_points has {pts.shape[0]} points for {s.size} markers; give exactly one per marker"
            )
        _check_points(pts, s, "task.target_points")
    if task.initial == "poses":
        what = f"{task.arms} rows of [x, y, z, rx, ry, rz] (positions within ±10 m, rotation vectors up to 2π rad)"
        poses = _float_array(task.initial_poses, "task.initial_poses", what)
        if (poses.shape != (task.arms, 6) or np.any(np.abs(poses[:, :3]) > 10.0)
                or np.any(np.linalg.norm(poses[:, 3:], axis=1) > 2 * math.pi)):
            raise ConfigError(f"task.initial_poses must be {what}, got {task.initial_poses!r}")
    return s


PLUGIN_GROUPS = ("perception", "estimator", "jacobian", "robot")


def validate_core(rc: RunConfig) -> None:
    """The core's part of :func:`validate_run`: object, task, controller and the top-level keys."""
    validate_task(rc.object, rc.task)
    validate_controller(rc.controller)
    check_dataclass(rc.viz, "viz")
    for f in dataclasses.fields(RunConfig):
        if "valid" in f.metadata:
            check_value(f.name, getattr(rc, f.name), f.metadata["valid"])


def validate_run(rc: RunConfig) -> None:
    """The one validation of a whole run configuration, before anything is built: every declared
    range of the core dataclasses, the relations between fields, and each chosen plugin's parameters
    (its Config dataclass: types, then declared ranges; undeclared numbers must be finite). Raises
    ConfigError naming the first bad key."""
    from dloctl import registry

    validate_core(rc)
    for group in PLUGIN_GROUPS:
        choice: PluginChoice = getattr(rc, group)
        cls = registry.load_class(group, choice.name)
        registry.validate_params(group, choice.name, cls, choice.params)


# parameters of a hardware plugin whose defaults only stand in for the cell's own values: left unset, the
# plugin would try a default address (robot=franka: 172.16.0.2 and .3, a connection that fails only after
# about a minute). (group, plugin) -> {key: what to give}
REQUIRED_PARAMS: dict[tuple[str, str], dict[str, str]] = {
    ("robot", "franka"): {"arms": "the cell's arms, e.g. robot.params.arms='[{host: 172.16.0.2, holds: s0, base_pose: [0,0,0,0,0,0]}, "
                                  "{host: 172.16.0.3, holds: sL, base_pose: [0.8,0,0,0,0,3.14159]}]' (conf/robot/franka.yaml)"},
}

# what a run that drives real arms must give instead of a default that needs a simulated object:
# (the setting, the default that needs one, what to give)
_HARDWARE_SETTINGS = (("task.initial", "random", "task.initial=current (or poses)"),
                      ("task.target", "random", "task.target=file task.target_file=PATH (or points)"),
                      ("perception", "sim", "perception=optitrack (or another real perception)"),
                      ("clock", "sim", "clock=realtime (or auto)"))


def _setting(rc: RunConfig, key: str) -> str:
    if key == "perception":
        return str(rc.perception.name)
    section, _, name = key.rpartition(".")
    return str(getattr(rc.task, name) if section == "task" else getattr(rc, name))


def validate_robot_choice(rc: RunConfig) -> None:
    """What a trial's robot needs of the rest of the run, checked before anything is built or connects
    (``dloctl run``): a plugin's :data:`REQUIRED_PARAMS` given; a robot that does not simulate its object
    (real arms) not combined with the defaults that need a simulated one (random initial shape and
    target, ``perception=sim``, ``clock=sim``): one line naming every such setting and what to give.
    Raises ConfigError."""
    from dloctl import registry

    robot = rc.robot.name
    params = rc.robot.params or {}
    for key, what in REQUIRED_PARAMS.get(("robot", robot), {}).items():
        if key not in params:
            raise ConfigError(f"robot={robot} needs robot.params.{key}: {what}")
    if registry.simulates(registry.load_class("robot", robot)):
        return
    bad = [(key, give) for key, default, give in _HARDWARE_SETTINGS if _setting(rc, key) == default]
    if bad:
        given = ", ".join(f"{k}={_setting(rc, k)}" for k, _ in bad)
        raise ConfigError(f"robot={robot} drives real arms, but {given}{': each' if len(bad) > 1 else ''} needs a simulating robot (robot=sim_rod): "
                          f"give {'; '.join(g for _, g in bad)}")


def _unknown_keys(cfg: Any, schema: type, prefix: str = "") -> list[str]:
    """Keys of the composed ``cfg`` that the dataclass ``schema`` does not declare (plugin params are
    free-form here: the plugin's Config checks them)."""
    names = {f.name: f for f in dataclasses.fields(schema)}
    out = []
    for key in cfg:
        full = f"{prefix}{key}"
        if key not in names:
            out.append(full)
            continue
        sub = names[key].type
        sub_cls = {"ObjectConfig": ObjectConfig, "TaskConfig": TaskConfig, "ControllerConfig": ControllerConfig,
                   "SafetyConfig": SafetyConfig, "WorkspaceConfig": WorkspaceConfig, "PluginChoice": PluginChoice,
                   "VizConfig": VizConfig}.get(str(sub))
        if sub_cls is not None and sub_cls is not PluginChoice and hasattr(cfg[key], "keys"):
            out += _unknown_keys(cfg[key], sub_cls, full + ".")
    return out


def compose_config(overrides: list[str]) -> tuple[Any, RunConfig]:
    """Compose ``conf/config.yaml`` with Hydra overrides (as given, not rewritten) and type-check it:
    (DictConfig, RunConfig). Composition or schema errors become one-line ConfigErrors carrying
    Hydra's cause."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    register_schemas()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=CONF_PACKAGE, version_base="1.3"):
            cfg = compose(config_name="config", overrides=list(overrides))
        rc = OmegaConf.to_object(cfg)
    except (HydraException, OmegaConfBaseException) as err:
        msg = " ".join(str(err).split())
        cause = err.__cause__
        if cause is not None and str(cause).strip():
            msg += ": " + str(cause).strip().splitlines()[0]
        raise ConfigError(msg) from None
    finally:
        GlobalHydra.instance().clear()
    assert isinstance(rc, RunConfig)
    unknown = _unknown_keys(cfg, RunConfig)
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]!r}: not part of the run configuration (check the spelling; `dloctl run --help` lists the groups)")
    validate_run(rc)
    return cfg, rc
