"""Robot plugin ``sim_rod``: a quasi-static simulated object held by simulated grippers.

At every step the equilibrium of the *true* object under the current gripper poses is solved
(warm-started clamped–clamped shooting). The true object differs from the controller's model by
configurable stiffness factors, and optionally by heterogeneity along s, anisotropy and rest curvature.
Grippers integrate the commanded twists (world frame) under speed and acceleration limits. Those parts,
and following the equilibrium branch, are the core's (:mod:`dloctl.simrobot`, shared with ``der_rod``). Optional
slippage moves the object's grasped end relative to a gripper, growing linearly to its amplitude.

The :class:`SimulatedObject` is exposed as ``robot.world`` so the ``sim`` perception reads the same
object (shared explicitly through the PluginContext, no globals).

Wrench sensing (``wrench_sensor``; docs/force_torque.md). ``ideal`` (default) returns the object's true
end wrenches. ``ft_sensor`` (a 6-axis F/T sensor between flange and gripper, e.g. an ATI Net F/T) and
``franka_estimate`` (Franka's ``O_F_ext_hat_K``, estimated from joint torques) return, per arm, what
the sensor reads, rotated to the world frame with moments about the gripper pose's origin:

    f = f_obj + m_g g + b_f + w_f,    m = m_obj + (c - p_g) x m_g g + b_m + w_m

(f_obj, m_obj the object's wrench on the gripper about p_g; m_g, c the mass and world centre of mass
of the gripper hanging between sensor and rod, ``gripper_mass_kg``/``gripper_com_m``; w white Gaussian
noise of σ ``wrench_noise_force_n``/``wrench_noise_moment_nm`` per axis). The kinds differ in the
bias b = ``wrench_bias``: fixed in the sensor's (gripper's) frame for ``ft_sensor``, which turns with
the gripper, fixed in the world (robot base) frame for ``franka_estimate``, whose offsets come from the
joint-torque sensors and the configured load. A new sample is taken every 1 / ``wrench_rate_hz`` of
simulated time (0: every simulation step) and held until the next; the noise comes from a stream of
its own, so switching the sensor on changes no other draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from dloctl_plugins.robots.sim_mocap import MocapServeConfig, start_mocap

from dloctl.contracts import PluginContext, Pose
from dloctl.errors import ConfigError, ConvergenceError, HardwareError
from dloctl.rod import RodModel, RodShape, solve_clamped_clamped
from dloctl.rod.so3 import exp_so3
from dloctl.simrobot import BranchFollowingWorld, GripperLimits, SimulatedGrippers, TrueObjectConfig, true_object_model
from dloctl.validation import spec

__all__ = ["SimRodRobot", "SimulatedObject", "SimRodConfig", "WrenchSensor", "WrenchSampler", "true_model"]


class WrenchSensor(StrEnum):
    """How ``wrenches()`` measures (module doc)."""

    ideal = "ideal"
    ft_sensor = "ft_sensor"
    franka_estimate = "franka_estimate"


@dataclass
class SimRodConfig(GripperLimits, TrueObjectConfig):
    """Parameters of the simulated object and grippers: the true object's factors
    (:class:`~dloctl.simrobot.TrueObjectConfig`) with GA's ``shear_factor``, the grippers' limits
    (:class:`~dloctl.simrobot.GripperLimits`), slippage, the wrench sensor, the Motive emulator and the
    model errors beyond stiffness."""

    shear_factor: float = spec(1.0, gt=0, le=1000.0)
    slip_along_m: float = spec(0.0, ge=-1.0, le=1.0, unit="m")  # final slip of the s = L end along its axis [m] (paper: 0.01-0.02)
    slip_about_rad: float = spec(0.0, ge=-2 * math.pi, le=2 * math.pi, unit="rad")  # final slip about the axis [rad] (paper: up to pi/2)
    slip_duration_s: float = spec(5.0, gt=0, le=1e4, unit="s")
    # wrench sensing (module doc): ideal = the object's true end wrenches, nothing else allowed
    wrench_sensor: WrenchSensor = WrenchSensor.ideal
    wrench_noise_force_n: float = spec(0.0, ge=0, le=1000.0, unit="N")  # σ per axis (F/T sensor ~0.05, Franka estimate ~0.5)
    wrench_noise_moment_nm: float = spec(0.0, ge=0, le=1000.0, unit="N m")  # σ per axis (~0.002 / ~0.05)
    # constant offset (fx, fy, fz [N], mx, my, mz [N m]): sensor frame for ft_sensor, world for franka_estimate
    wrench_bias: list[float] = spec([0.0] * 6, ge=-1000.0, le=1000.0, length=6)
    wrench_rate_hz: float = spec(0.0, ge=0, le=1e5, unit="Hz")  # sample rate; 0: a sample every simulation step
    gripper_mass_kg: float = spec(0.0, ge=0, le=100.0, unit="kg")  # hanging between sensor and rod (not compensated by the sensor)
    gripper_com_m: list[float] = spec([0.0, 0.0, 0.0], ge=-1.0, le=1.0, length=3, unit="m")  # in the gripper frame, from the rod end [m]
    # the object's markers streamed over NatNet by a Motive emulator (plugins/robots/sim_mocap.py)
    mocap: MocapServeConfig = field(default_factory=MocapServeConfig)
    # model errors beyond stiffness (docs/robustness.md). Each is a magnitude a; a trial draws its own
    # realization uniformly in [-a, a] (per marker, per end, per axis) from a stream of its seed, so
    # switching one on changes no other draw. The drawn values are in setup.json's object_truth.
    marker_arclength_error_m: float = spec(0.0, ge=0, le=0.05, unit="m", why="markers glued off their configured arclengths (real: ±0.005)")
    length_error: float = spec(0.0, ge=0, le=0.1, why="relative error of the object's length (real: ±0.01)")
    weight_error: float = spec(0.0, ge=0, le=0.9, why="relative error of the weight per length (real: ±0.2)")
    grasp_offset_m: float = spec(0.0, ge=0, le=0.05, unit="m", why="each grasped end off its TCP, per gripper axis (real: ±0.003)")
    grasp_offset_rad: float = spec(0.0, ge=0, le=0.5, unit="rad", why="each grasped end turned in its gripper, per axis (real: ±0.05)")
    creep_time_s: float = spec(0.0, ge=0, le=1e6, unit="s", why="plastic set: rest curvature creeps to the current one, time constant (0: off)")
    creep_pieces: int = spec(8, ge=1, le=100, why="pieces along s over which the rest curvature creeps")


def true_model(model: RodModel, cfg: SimRodConfig, errors: ModelErrors | None = None) -> RodModel:
    """The simulated object's true parameters derived from the controller's model
    (:func:`~dloctl.simrobot.true_object_model` with ``shear_factor``; with ``errors``, its length and
    weight per length; with ``creep_time_s``, refined into ``creep_pieces`` pieces)."""
    true = true_object_model(model, cfg, "sim_rod", cfg.shear_factor)
    try:
        if errors is not None and errors.length_factor != 1.0:
            true = true.stretched(errors.length_factor)
        if errors is not None and errors.weight_factor != 1.0:
            true = true.with_options(linear_density=true.linear_density * errors.weight_factor)
        if cfg.creep_time_s > 0:
            true = true.refined(cfg.creep_pieces)
    except ValueError as err:
        raise ConfigError(f"robot sim_rod: {err}") from None
    return true


_NOISE_STREAM = 0x57524E43  # spawn key of the wrench-noise stream ("WRNC"), never one of spawn()'s small indices
_ERROR_STREAM = 0x4D455252  # ... of the model-error realization ("MERR")


def _noise_stream(rng: np.random.Generator, key: int = _NOISE_STREAM) -> np.random.Generator:
    """A generator of its own derived from the run's ``rng`` without drawing from it or spawning (so
    every other plugin's draws stay what they were)."""
    ss = getattr(rng.bit_generator, "seed_seq", None)
    if isinstance(ss, np.random.SeedSequence):
        return np.random.default_rng(np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, key)))
    return rng.spawn(1)[0]  # pragma: no cover - a generator not built from a SeedSequence


@dataclass
class ModelErrors:
    """One trial's realization of the model errors (SimRodConfig's magnitudes): per marker the arclength
    offset [m], the length and weight factors, per grasped end the offset of the rod end in its gripper
    frame (translation [m], rotation vector [rad]: end = gripper * offset)."""

    marker_offsets_m: np.ndarray
    length_factor: float = 1.0
    weight_factor: float = 1.0
    grasp: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # per grasped end, in gripper order

    @classmethod
    def draw(cls, cfg: SimRodConfig, rng: np.random.Generator, n_markers: int, grasped: int) -> ModelErrors:
        """Draw all of them, always in the same order, so each option's values do not depend on the others'
        magnitudes (a zero magnitude draws and scales to zero)."""
        r = _noise_stream(rng, _ERROR_STREAM)
        def u(n: int) -> np.ndarray:
            return r.uniform(-1.0, 1.0, size=n)

        marker = u(n_markers) * cfg.marker_arclength_error_m
        length = 1.0 + float(u(1)[0]) * cfg.length_error
        weight = 1.0 + float(u(1)[0]) * cfg.weight_error
        grasp = [(u(3) * cfg.grasp_offset_m, u(3) * cfg.grasp_offset_rad) for _ in range(grasped)]
        return cls(marker, length, weight, grasp)

    def to_dict(self) -> dict[str, Any]:
        return {"marker_offsets_m": self.marker_offsets_m.tolist(), "length_factor": self.length_factor,
                "weight_factor": self.weight_factor,
                "grasp_offsets": [{"translation_m": d.tolist(), "rotation_rad": w.tolist()} for d, w in self.grasp]}


class WrenchSampler:
    """The simulated wrench sensor of every arm (module doc): a sample every 1 / ``rate_hz`` [s] of
    simulated time (every step when 0), held in between.

    ``sample`` takes the true wrenches (n_arms, 6) the object exerts on the grippers (world frame,
    moments about each gripper pose's origin) and the gripper poses; ``reading`` is the held sample."""

    def __init__(self, cfg: SimRodConfig, rng: np.random.Generator, gravity: np.ndarray) -> None:
        self.kind = WrenchSensor(cfg.wrench_sensor)
        self.sigma_f, self.sigma_m = float(cfg.wrench_noise_force_n), float(cfg.wrench_noise_moment_nm)
        self.bias = np.asarray(cfg.wrench_bias, dtype=float)
        self.rate_hz = float(cfg.wrench_rate_hz)
        self.weight = float(cfg.gripper_mass_kg) * np.asarray(gravity, dtype=float)  # [N], world
        self.com = np.asarray(cfg.gripper_com_m, dtype=float)  # gripper frame, from the rod end [m]
        self.rng = _noise_stream(rng)
        self.reading: np.ndarray | None = None
        self.samples = 0
        self._index: int | None = None

    def due(self, time_s: float) -> bool:
        """Whether a new sample is taken at ``time_s`` (the first of its sample period)."""
        if self.rate_hz == 0.0:
            return True
        k = math.floor(time_s * self.rate_hz + 1e-9)  # the tolerance keeps k/rate itself in period k
        if k == self._index:
            return False
        self._index = k
        return True

    def sample(self, true: np.ndarray, grippers: list[Pose]) -> None:
        out = np.empty_like(true)
        for i, g in enumerate(grippers):
            f = true[i, :3] + self.weight
            m = true[i, 3:] + np.cross(g.R @ self.com, self.weight)
            if self.kind is WrenchSensor.ft_sensor:
                f, m = f + g.R @ self.bias[:3], m + g.R @ self.bias[3:]
            else:
                f, m = f + self.bias[:3], m + self.bias[3:]
            out[i, :3] = f + self.rng.normal(0.0, self.sigma_f, 3) if self.sigma_f else f
            out[i, 3:] = m + self.rng.normal(0.0, self.sigma_m, 3) if self.sigma_m else m
        self.reading = out
        self.samples += 1


class SimulatedObject(BranchFollowingWorld[RodShape]):
    """The true object between its grasped ends, solved by clamped–clamped shooting (world frame, SI).

    ``arms`` = 2: ends s = 0 and s = L follow grippers 0 and 1; ``arms`` = 1: s = 0 is clamped at
    ``base_pose`` and gripper 0 holds s = L. Branch following: :class:`~dloctl.simrobot.BranchFollowingWorld`.
    """

    plugin = "sim_rod"

    def __init__(self, model: RodModel, marker_s: np.ndarray, arms: int, base_pose: Pose | None,
                 grasp: list[tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        super().__init__(model, marker_s, arms, base_pose)
        # per grasped end (gripper order): the rod end's pose in its gripper's frame (d [m], R); None: at the TCP
        self.grasp = None if not grasp or not any(np.any(d) or np.any(w) for d, w in grasp) else \
            [(np.asarray(d, dtype=float), exp_so3(np.asarray(w, dtype=float))) for d, w in grasp]

    def end_poses(self, grippers: list[Pose]) -> tuple[Pose, Pose]:
        """(s = 0, s = L) end poses: each grasped end at its gripper pose times its grasp offset."""
        if self.grasp is not None:
            grippers = [Pose(g.p + g.R @ d, g.R @ R) for g, (d, R) in zip(grippers, self.grasp, strict=True)]
        return super().end_poses(grippers)

    def _solve(self, start: Pose, end: Pose, guess: RodShape | None) -> RodShape:
        """The true object's equilibrium between two end poses: shooting from ``guess``'s Γ0, or by
        continuation with a stability check when no guess."""
        return solve_clamped_clamped(
            self.model, (start.p, start.R), (end.p, end.R), guess=None if guess is None else guess.gamma0,
            check_stability=guess is None,
        )

    def markers(self) -> np.ndarray:
        """True marker positions (n_c, 3) [m]."""
        return self.markers_of(self.placed())

    def markers_of(self, shape: RodShape) -> np.ndarray:
        """Where ``shape`` puts the true markers (n_c, 3) [m]."""
        return np.array([shape.at(s).p for s in self.marker_s])


class SimRodRobot(SimulatedGrippers):
    """Simulated grippers (:class:`~dloctl.simrobot.SimulatedGrippers`) driving a :class:`SimulatedObject`."""

    Config = SimRodConfig
    plugin = "sim_rod"

    def __init__(self, config: SimRodConfig, context: PluginContext) -> None:
        self.config = config
        super().__init__(config, context.arms)
        self.errors = ModelErrors.draw(config, context.rng, len(context.marker_s), context.arms)
        model = true_model(context.model, config, self.errors)
        marker_s = np.clip(np.asarray(context.marker_s, dtype=float) + self.errors.marker_offsets_m, 0.0, model.length)
        self.world = SimulatedObject(model, marker_s, context.arms, context.base_pose, self.errors.grasp)
        self.sensor: WrenchSampler | None = None
        self._mocap: Any = None
        if WrenchSensor(config.wrench_sensor) is not WrenchSensor.ideal:
            self.sensor = WrenchSampler(config, context.rng, self.world.model.gravity)
        else:
            for name in ("wrench_noise_force_n", "wrench_noise_moment_nm", "wrench_rate_hz", "gripper_mass_kg"):
                if getattr(config, name) != 0:
                    raise ConfigError(f"robot.params.{name}={getattr(config, name)!r} needs a sensor model: "
                                      "robot.params.wrench_sensor=ft_sensor or franka_estimate (ideal has no errors)")
            for name in ("wrench_bias", "gripper_com_m"):
                if any(getattr(config, name)):
                    raise ConfigError(f"robot.params.{name}={list(getattr(config, name))!r} needs a sensor model: "
                                      "robot.params.wrench_sensor=ft_sensor or franka_estimate (ideal has no errors)")
        if context.initial_poses is not None:
            self.place(context.initial_poses)

    # ------------------------------------------------------------------ simulation only
    def place(self, poses: list[Pose]) -> None:
        """Put the grippers at ``poses`` (one per arm) and settle the object there from scratch."""
        self._place_grippers(poses)
        self.world.reset()
        start, end = self.world.end_poses(self._object_ends())
        self.world.settle(start, end)
        if self.sensor is not None:
            self.sensor.due(self.time_s)
            self._sample()

    def _sample(self) -> None:
        """A new sensor sample of the object's current wrenches."""
        assert self.sensor is not None
        true = self.true_wrenches()
        if true is not None:
            self.sensor.sample(true, self._poses)

    def _slip(self) -> tuple[float, float]:
        c = self.config
        if c.slip_along_m == 0.0 and c.slip_about_rad == 0.0:
            return 0.0, 0.0
        frac = min(1.0, self.time_s / max(c.slip_duration_s, 1e-9))
        return c.slip_along_m * frac, c.slip_about_rad * frac

    def _object_ends(self) -> list[Pose]:
        """Object end poses: the gripper poses, the s = L one shifted by the current slip."""
        along, about = self._slip()
        poses = list(self._poses)
        if along or about:
            g = poses[-1]
            poses[-1] = Pose(g.p + g.R[:, 2] * along, g.R @ exp_so3(np.array([0.0, 0.0, about])))
        return poses

    # ------------------------------------------------------------------ Robot protocol
    def command(self, twists: np.ndarray, dt_s: float) -> None:
        """Follow the twists (world frame) for ``dt_s`` [s] under the limits, then settle the object (the
        s = L end slipped by now), creep and sample the wrench sensor when due. Raises HardwareError if
        the object has no equilibrium there."""
        self._move_grippers(twists, dt_s)
        start, end = self.world.end_poses(self._object_ends())
        try:
            self.world.settle(start, end)
        except ConvergenceError as err:
            raise HardwareError(f"simulated object has no equilibrium at the commanded poses: {err}") from None
        if self.config.creep_time_s > 0:
            self._creep(dt_s)
        if self.sensor is not None and self.sensor.due(self.time_s):
            self._sample()

    def _creep(self, dt_s: float) -> None:
        """Plastic set: each piece's rest curvature u* moves towards the piece's mean current curvature
        u by dt / creep_time_s of the difference (first order, time constant creep_time_s). u - u* =
        K^-1 R^T m at every node (the constitutive law, local frame); the new rest curvature takes
        effect from the next solve (warm-started from the current shape)."""
        shape, model = self.world.shape, self.world.model
        if shape is None:
            return
        excess = np.einsum("nji,nj->ni", shape.R, shape.m)  # R^T m, local frame
        piece = np.clip(np.searchsorted(model.breaks, shape.s, side="right") - 1, 0, model.breaks.size - 2)
        excess /= model.bending_stiffness[piece]
        counts = np.bincount(piece, minlength=model.breaks.size - 1)[:, None]
        mean = np.stack([np.bincount(piece, weights=excess[:, k], minlength=model.breaks.size - 1) for k in range(3)], axis=1)
        mean = np.divide(mean, counts, out=np.zeros_like(mean), where=counts > 0)
        rate = min(1.0, dt_s / self.config.creep_time_s)
        self.world.model = model.with_options(rest_curvature=model.rest_curvature + rate * mean)

    def truth(self) -> dict[str, Any]:
        """The true object's realized model errors (setup.json's ``object_truth``)."""
        out = self.errors.to_dict()
        out["marker_s"] = self.world.marker_s.tolist()
        out["length"] = self.world.model.length
        return out

    def wrenches(self) -> np.ndarray | None:
        """Force and moment the object exerts on each gripper (world frame): (n0, m0) at s = 0 and
        (-n(L), -m(L)) at s = L, n and m being the internal force and moment of the rod; with a sensor
        model (``wrench_sensor``), the held sample of what the sensor reads (module doc)."""
        if self.sensor is not None:
            return None if self.sensor.reading is None else self.sensor.reading.copy()
        return self.true_wrenches()

    def true_wrenches(self) -> np.ndarray | None:
        """(n_arms, 6) the object's true wrench on each gripper, world frame, moments about the gripper
        pose's origin (the rod end's, unless the end has slipped or sits off the TCP: grasp offset)."""
        shape = self.world.shape
        if shape is None:
            return None
        rows = []
        start, end = self.world.end_poses(self._object_ends())  # where the rod ends are held (exactly the TCPs without offsets)
        ends = [(shape.n[0], shape.m[0], start.p), (-shape.n[-1], -shape.m[-1], end.p)][2 - self.arms:]
        for (f, m, p_end), g in zip(ends, self._poses, strict=True):
            lever = p_end - g.p
            rows.append(np.concatenate([f, m + np.cross(lever, f) if np.any(lever) else m]))
        return np.vstack(rows)

    def open(self) -> None:
        """Nothing to connect (the simulation is built with the plugin); with ``mocap.serve`` the Motive
        emulator starts streaming the object's markers (HardwareError if its port cannot be bound)."""
        if self._mocap is None and self.config.mocap.serve:
            self._mocap = start_mocap(self.config.mocap, self._true_markers, self.grippers, seed=0)

    def _true_markers(self) -> np.ndarray:
        """The emulator's source (its own thread): the object's markers, NaN before it is placed."""
        try:
            return self.world.markers()
        except Exception:  # not placed yet, or a shape being replaced: nothing visible this frame
            return np.full((len(self.world.marker_s), 3), np.nan)

    def close(self) -> None:
        self.stop()
        if self._mocap is not None:
            self._mocap.stop()
            self._mocap = None
