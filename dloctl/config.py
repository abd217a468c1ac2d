"""Structured schemas of the core config groups (object, task, controller) and of the top-level run.

They are stored in Hydra's ConfigStore (``*_schema``) and referenced from the YAML defaults lists, so
every YAML file is type-checked against them. Plugin groups (perception, estimator, jacobian, robot)
carry only ``name`` and free-form ``params``: the registry validates ``params`` against the chosen
plugin's own Config dataclass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from dloctl.errors import ConfigError
from dloctl.rod import RodModel

__all__ = [
    "ObjectConfig",
    "TaskConfig",
    "ControllerConfig",
    "SafetyConfig",
    "PluginChoice",
    "RunConfig",
    "register_schemas",
    "build_model",
    "validate_task",
    "validate_controller",
    "compose_config",
    "CONF_PACKAGE",
]

CONF_PACKAGE = "dloctl_conf"  # the installed package holding conf/


@dataclass
class ObjectConfig:
    """A deformable linear object, as the controller models it. SI units.

    ``section`` is ``circular`` (radius), ``rectangular`` (width x height) or ``stiffness`` (explicit
    EI / GJ / EA / GA and linear density for composite cables whose stiffness is measured).
    """

    name: str = "object"
    description: str = ""
    length: float = 0.5
    section: str = "circular"
    radius: float = 0.005
    width: float = 0.01
    height: float = 0.01
    youngs_modulus: float = 1e6
    poisson_ratio: float = 0.5
    density: float = 1000.0
    bending_stiffness: list[float] = field(default_factory=list)  # section=stiffness: [EIx, EIy] [N m^2]
    torsional_stiffness: float = 0.0  # GJ [N m^2]
    axial_stiffness: float = 0.0  # EA [N]
    shear_stiffness: float = 0.0  # GA [N]
    linear_density: float = 0.0  # [kg/m]
    gravity: list[float] = field(default_factory=lambda: [0.0, 0.0, -9.81])
    n_segments: int = 100
    markers: list[float] = field(default_factory=lambda: [0.125, 0.25, 0.375])  # arclengths [m]


@dataclass
class WorkspaceConfig:
    """Random poses of the grasped ends (seeded). Initial: base near ``base_position``, far end at a
    distance ``separation`` x L along a direction within ``direction_spread_rad`` of +x, orientations
    within ``tilt_rad`` of the nominal (tangent along the separation). Target: see below."""

    base_position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    base_jitter_m: float = 0.03
    separation: list[float] = field(default_factory=lambda: [0.6, 0.85])
    direction_spread_rad: float = 0.35
    tilt_rad: float = 0.5
    # Targets: each gripper moved from its initial pose by a random translation of length in
    # target_translation_m and a random rotation up to target_rotation_rad (the object is then carried
    # there, so the target is attainable). Gives initial errors like the paper's (~50-200 mm).
    target_translation_m: list[float] = field(default_factory=lambda: [0.03, 0.12])
    target_rotation_rad: float = 0.4
    max_separation: float = 0.9  # fraction of L


@dataclass
class TaskConfig:
    """The shape-control task.

    ``arms``: 2 (bi-arm) or 1 (s = 0 clamped at ``base_pose``). ``target``: ``random`` (an attainable
    shape: the true object's equilibrium under random gripper poses) or ``points`` (``target_points``,
    one per marker). ``initial``: ``random`` (seeded) or ``poses`` (``initial_poses``).
    """

    name: str = "biarm"
    arms: int = 2
    target: str = "random"
    target_points: list[Any] = field(default_factory=list)  # [[x, y, z], ...] [m]; checked by validate_task
    initial: str = "random"
    initial_poses: list[Any] = field(default_factory=list)  # per arm: x y z rx ry rz (rotvec)
    base_pose: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 1.5707963267948966, 0.0])
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    tolerance_mm: float = 1.0
    window: int = 10  # iterations the mean error must stay below tolerance
    timeout_s: float = 30.0  # simulated (or wall) seconds
    max_iterations: int = 5000
    stall_s: float = 5.0  # stop when the mean error has not improved by stall_ratio for this long
    stall_ratio: float = 0.02
    min_initial_error_mm: float = 20.0  # random tasks: resample targets closer than this


@dataclass
class SafetyConfig:
    """Limits the supervisor enforces between the law and every robot."""

    max_speed_m_s: float = 0.10
    max_angular_speed_rad_s: float = 0.6
    max_accel_m_s2: float = 1.0
    max_angular_accel_rad_s2: float = 6.0
    workspace_min: list[float] = field(default_factory=lambda: [-1.0, -1.0, -1.0])
    workspace_max: list[float] = field(default_factory=lambda: [1.5, 1.0, 1.0])
    separation_margin: float = 0.02  # grippers never farther apart than L (1 - margin)
    sigma_min: float = 1e-6  # stop when the force/moment block's smallest singular value falls below
    stale_timeout_s: float = 0.5  # stop when no new perception frame arrives for this long


@dataclass
class ControllerConfig:
    """Paper eqs. (2)-(3): Γ0,k+1 = Γ̂0,k + K J^† ε, then v_t = -K_t e_t, v_a = -K_a e_a."""

    gain: float = 0.05  # K
    gain_min: float = 0.01
    gain_max: float = 0.5
    gain_step: float = 0.01
    damping: float = 1e-3  # ε_d of the damped pseudo-inverse (scaled, dimensionless)
    translation_gain: float = 20.0  # K_t [1/s]
    rotation_gain: float = 20.0  # K_a [1/s]
    dt_s: float = 0.01  # control period (simulation step) [s]
    # A new shape step (estimate, Jacobian, eq. 2) is taken once the grippers are this close to the
    # current targets; until then the cycle keeps tracking them (eq. 3). This is the paper's regime —
    # the arms reach each target within a control period — and it keeps the integrating estimator of
    # eq. (4) from winding up while the arms are speed-limited. 0 (default) disables the gate; use
    # e.g. 0.002 m / 0.02 rad with estimator=vision.
    settle_translation_m: float = 0.0
    settle_rotation_rad: float = 0.0
    settle_max_cycles: int = 10  # ... or after this many tracking cycles (a target the arms cannot reach)
    # Trust region of eq. (2): the step K J^† ε is scaled down so that its linearised end-pose
    # increment (J_end ΔΓ0) is at most ``step_limit`` times the offset at which eq. (3) reaches the
    # speed limits (max_speed / K_t, max_angular_speed / K_a). The arms move along the chord to the
    # target pose; a short chord is the tangent the Jacobian predicts. 0 disables the limit.
    step_limit: float = 1.0
    # How eq. (2)'s step becomes gripper targets: "integrated" (the paper: integrate Γ0,k+1 and take
    # the s = L pose) or "tangent" (the linearised increment J_end ΔΓ0). Near a fold of the
    # equilibrium branch the end-pose map is ill-conditioned: the few-percent difference between the
    # chord and the tangent then moves the two ends out of the ratio the Jacobian assumed, and the
    # markers move against the prediction (measured: cosine -0.4 on a rubber band with an exact model).
    end_targets: str = "tangent"
    # Fold guard (dloctl.control.fold): below the margin ``fold_zone`` the step is bent so the margin
    # h = σ_min(scaled ∂end pose/∂(n0, m0)) decays at most by ``fold_rate`` of its distance to
    # ``fold_floor`` per cycle. fold_zone = 0 disables it.
    fold_zone: float = 0.005
    fold_floor: float = 0.002
    fold_rate: float = 0.2
    # Null-space margin ascent (same module): below the margin ``fold_ascent_zone`` a component in the
    # null space of the marker Jacobian (3 dimensions for two arms and three markers: it moves no
    # marker to first order) is added so the margin changes by at least ``fold_ascent_rate`` x
    # (fold_ascent_zone - h) per cycle (0: does not fall), at most ``fold_ascent_cap`` x the step's own
    # size. It steers the approach around a fold before the barrier has to stop it (measured on the
    # rubber band: 31 -> 35 of 35 converged). It needs redundancy: with one arm and three markers
    # there is no null space and it does nothing. fold_ascent_zone = 0 disables it.
    fold_ascent_zone: float = 0.01
    fold_ascent_rate: float = 0.0
    fold_ascent_cap: float = 1.0
    # ... released (for the rest of the trial, with end_targets reverting to "integrated") once it has
    # held the mean error from improving for this long; 0 never releases it
    fold_release_s: float = 2.5
    cosine_window: int = 10  # iterations summed for the cosine-similarity metric
    cosine_min_motion_mm: float = 3.0  # below this measured motion the cosine metric is not defined
    safety: SafetyConfig = field(default_factory=SafetyConfig)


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
    seed: int = 0
    ui: str = "console"  # console | tui | none
    run_dir: str = ""  # filled by the CLI from Hydra's run dir


def register_schemas() -> None:
    """Store the schemas in Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=RunConfig)
    cs.store(group="object", name="object_schema", node=ObjectConfig)
    cs.store(group="task", name="task_schema", node=TaskConfig)
    cs.store(group="controller", name="controller_schema", node=ControllerConfig)
    for group in ("perception", "estimator", "jacobian", "robot"):
        cs.store(group=group, name=f"{group}_schema", node=PluginChoice)


def build_model(obj: ObjectConfig) -> RodModel:
    """The controller's RodModel from an object config (raises ParameterError naming the value)."""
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
    """Raise ConfigError naming the first bad controller option (the fold guard and target options)."""
    if c.end_targets not in ("tangent", "integrated"):
        raise ConfigError(f"controller.end_targets must be 'tangent' or 'integrated', got {c.end_targets!r}")
    if c.step_limit < 0:
        raise ConfigError(f"controller.step_limit must be >= 0 (0 disables the trust region), got {c.step_limit!r}")
    if c.fold_zone < 0 or (c.fold_zone > 0 and not (0 <= c.fold_floor <= c.fold_zone and 0 < c.fold_rate <= 1)):
        raise ConfigError(
            "controller.fold_zone/fold_floor/fold_rate: need 0 <= fold_floor <= fold_zone and 0 < fold_rate <= 1, "
            f"got {c.fold_zone!r}, {c.fold_floor!r}, {c.fold_rate!r}"
        )
    for key, value, ok, valid in (
        ("fold_ascent_zone", c.fold_ascent_zone, lambda v: v >= 0, "a margin >= 0 (0 disables the ascent)"),
        ("fold_ascent_rate", c.fold_ascent_rate, lambda v: 0 <= v <= 1, "a fraction per cycle in [0, 1]"),
        ("fold_ascent_cap", c.fold_ascent_cap, lambda v: v > 0, "a factor > 0 of the step's size"),
    ):
        if not (math.isfinite(value) and ok(value)):
            raise ConfigError(f"controller.{key} must be {valid}, got {value!r}")


def validate_task(obj: ObjectConfig, task: TaskConfig) -> np.ndarray:
    """Check markers and explicit objective points before anything moves; return marker arclengths."""
    s = np.asarray(obj.markers, dtype=float)
    if s.size == 0:
        raise ConfigError("object.markers is empty; give at least one marker arclength in [0, L]")
    for v in s.tolist():
        if not np.isfinite(v) or v < 0.0 or v > obj.length:
            raise ConfigError(f"object.markers: arclength {v!r} is outside [0, {obj.length}] (the object length)")
    if np.any(np.diff(s) <= 0):
        raise ConfigError(f"object.markers must increase strictly along the object, got {s.tolist()}")
    if task.arms not in (1, 2):
        raise ConfigError(f"task.arms must be 1 or 2, got {task.arms!r}")
    if task.target not in ("random", "points"):
        raise ConfigError(f"task.target must be random or points, got {task.target!r}")
    if task.initial not in ("random", "poses"):
        raise ConfigError(f"task.initial must be random or poses, got {task.initial!r}")
    if task.tolerance_mm <= 0:
        raise ConfigError(f"task.tolerance_mm must be > 0, got {task.tolerance_mm!r}")
    if task.target == "points":
        pts = np.asarray(task.target_points, dtype=float)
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
        if not np.all(np.isfinite(pts)):
            raise ConfigError(f"task.target_points must be finite, got {task.target_points!r}")
        for i in range(s.size - 1):
            d = float(np.linalg.norm(pts[i + 1] - pts[i]))
            if d > (s[i + 1] - s[i]) * (1 + 1e-9):
                raise ConfigError(
                    f"task.target_points[{i}] and [{i + 1}] are {d:.4f} m apart but their markers only "
                    f"{s[i + 1] - s[i]:.4f} m apart along the object: unattainable"
                )
    if task.initial == "poses":
        poses = np.asarray(task.initial_poses, dtype=float)
        if poses.shape != (task.arms, 6):
            raise ConfigError(
                f"task.initial_poses must be {task.arms} rows of [x, y, z, rx, ry, rz], got {task.initial_poses!r}"
            )
    return s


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
    return cfg, rc
