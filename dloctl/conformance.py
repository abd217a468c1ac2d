"""Conformance checks any plugin author can run against a plugin: ``dloctl check-plugin robot=acme``
or, from Python, :func:`check_plugin` (the test suite runs it on every built-in).

Each check builds the plugin the way a trial does (``registry.build``, in a standard scene: the steel
cable model, 3 markers, the given number of arms), then exercises what the contract in
:mod:`dloctl.contracts` promises without hardware:

- the Config dataclass: its defaults pass the declared ranges (:mod:`dloctl.validation`);
- construction does no network I/O (socket connects are refused while it runs);
- the group's Protocol, and the optional capabilities it declares (SimulatingRobot, AdaptingEstimator,
  SensitivityJacobian: ``compute_with`` gives ``compute``'s Jacobian, the columns of directions whose
  sensitivities are known without a model derivative, and with ``shape`` the model's positions there);
- ``stop()`` and ``close()`` are idempotent; a simulating robot's ``command`` keeps poses finite;
- what the group returns has the documented shapes and is finite (a Frame of (n_c, 3) markers, a
  JacobianResult with J (3 n_c, 12), a finite Γ̂0 from ``initialize``).

Robots that are not simulating and every perception plugin are checked up to ``open()`` (not called:
it needs the device) unless ``open_device=True`` (``open=1`` on the command line). A perception plugin
is built with a ``sim_rod`` robot's world in its context, so the built-in ``sim`` perception can be
exercised with ``open=1``. Each failed expectation is one line in the returned list; empty means
conformant.
"""

from __future__ import annotations

import contextlib
import dataclasses
import socket
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from dloctl import registry
from dloctl.contracts import (
    GROUP_PROTOCOLS,
    AdaptingEstimator,
    EstimatorInput,
    Frame,
    JacobianResult,
    ParameterDirections,
    PluginContext,
    Pose,
    SensitivityJacobian,
    SimulatedWorld,
    SimulatingRobot,
    missing_members,
)
from dloctl.errors import DloctlError
from dloctl.validation import check_dataclass

__all__ = ["check_plugin", "scene_context"]


@contextlib.contextmanager
def _no_network() -> Iterator[None]:
    """Refuse socket connections and binds while the plugin is constructed (construction must do no I/O)."""

    def refuse(*_args: Any, **_kw: Any) -> None:
        raise OSError("dloctl conformance: network I/O during construction (connect in open())")

    patched: list[tuple[Any, str]] = [(socket.socket, "connect"), (socket.socket, "bind"), (socket, "create_connection")]
    saved = [getattr(owner, name) for owner, name in patched]
    for owner, name in patched:
        setattr(owner, name, refuse)
    try:
        yield
    finally:
        for (owner, name), original in zip(patched, saved, strict=True):
            setattr(owner, name, original)


def scene_context(arms: int = 2, seed: int = 0) -> tuple[PluginContext, list[Pose]]:
    """The standard scene: steel cable model (the ``steel_cable`` object's defaults), markers at L/4,
    L/2, 3L/4, the s = 0 end at the origin with the tangent along +x, s = L at 0.8 L along +x."""
    from dloctl.config import ObjectConfig, build_model
    from dloctl.loop.task import tangent_frame

    model = build_model(ObjectConfig(length=0.8, radius=0.002, youngs_modulus=5e9, poisson_ratio=0.303, density=6240.0,
                                     markers=[0.2, 0.4, 0.6]))
    R = tangent_frame(np.array([1.0, 0.0, 0.0]))
    start, end = Pose(np.zeros(3), R), Pose(np.array([0.8 * model.length, 0.0, 0.0]), R)
    base = start if arms == 1 else None
    ctx = PluginContext(model=model, marker_s=np.array([0.2, 0.4, 0.6]), arms=arms, rng=np.random.default_rng(seed),
                        base_pose=base)
    return ctx, [start, end] if arms == 2 else [end]


def _try(problems: list[str], what: str, fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except Exception as err:  # noqa: BLE001  # every failure becomes one line of the report
        problems.append(f"{what}: {type(err).__name__}: {err}")
        return None


def _finite(x: Any) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x, dtype=float))))


def check_plugin(group: str, name: str, params: dict[str, Any] | None = None, arms: int = 2,
                 open_device: bool = False, world: SimulatedWorld | None = None) -> list[str]:
    """Run the conformance checks on plugin ``name`` of ``group``; returns the problems found.
    ``world``: a simulated object for the perception and Jacobian plugins that read one (default: a ``sim_rod``
    robot's, placed in the standard scene)."""
    problems: list[str] = []
    cls = _try(problems, "load", lambda: registry.load_class(group, name))
    if cls is None:
        return problems
    defaults = _try(problems, "Config() defaults", lambda: cls.Config())
    if defaults is not None:
        _try(problems, "Config defaults inside their declared ranges", lambda: check_dataclass(defaults, f"{group}.params"))
        for f in dataclasses.fields(defaults):
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                problems.append(f"Config.{f.name} has no default (every parameter needs one)")
    if arms not in (1, 2):
        raise DloctlError(f"check-plugin: arms must be 1 or 2, got {arms!r}")
    ctx, poses = scene_context(arms)
    sim_robot = None
    reads_world = group in ("perception", "jacobian")
    if reads_world and world is None:
        # the sim perception reads a simulated world, jacobian=oracle differentiates one: the scene's
        # sim_rod, placed (for a Jacobian only where sim_rod is installed: another Jacobian ignores it)
        try:
            sim_robot = registry.build("robot", "sim_rod", {}, scene_context(arms)[0])
            sim_robot.place(poses)  # type: ignore[attr-defined]  # sim_rod is a SimulatingRobot
            world = sim_robot.world  # type: ignore[attr-defined]
        except DloctlError:
            if group == "perception":
                raise
    if reads_world:
        ctx.world = world
    with _no_network():
        plugin = _try(problems, "construction from Config without I/O", lambda: registry.build(group, name, params or {}, ctx))
    if plugin is None:
        return problems
    missing = missing_members(plugin, GROUP_PROTOCOLS[group])
    if missing:
        problems.append(f"missing members of dloctl.contracts.{GROUP_PROTOCOLS[group].__name__}: {', '.join(missing)}")
        return problems
    # exercised: pure plugins always, a simulating robot always, a device plugin only when asked to open it
    # (a perception plugin cannot say whether it reads the simulated world, so it counts as a device)
    if open_device or group in ("estimator", "jacobian") or isinstance(plugin, SimulatingRobot):
        n_before = len(problems)
        if hasattr(plugin, "open"):
            _try(problems, "open()", plugin.open)
        if len(problems) > n_before:  # a device that does not open cannot be exercised
            return problems
        {"robot": _check_robot, "perception": _check_perception, "estimator": _check_estimator,
         "jacobian": _check_jacobian}[group](plugin, ctx, poses, problems)
    for method in ("stop", "close", "close"):  # idempotent: twice in a row must be fine
        if hasattr(plugin, method):
            _try(problems, f"{method}() (called twice)", getattr(plugin, method))
    if sim_robot is not None:
        sim_robot.close()
    return problems


def _check_robot(robot: Any, ctx: PluginContext, poses: list[Pose], problems: list[str]) -> None:
    if isinstance(robot, SimulatingRobot):
        if missing_members(robot.world, SimulatedWorld):
            problems.append(f"SimulatingRobot.world lacks {', '.join(missing_members(robot.world, SimulatedWorld))}")
            return
        _try(problems, "place()", lambda: robot.place(poses))
    grippers = _try(problems, "grippers()", robot.grippers)
    if grippers is None:
        return
    if len(grippers) != ctx.arms:
        problems.append(f"grippers() returned {len(grippers)} poses for {ctx.arms} arms")
    for i, g in enumerate(grippers):
        if np.shape(g.p) != (3,) or np.shape(g.R) != (3, 3) or not (_finite(g.p) and _finite(g.R)):
            problems.append(f"grippers()[{i}] is not a finite pose (p (3,), R (3, 3))")
    twists = np.zeros((ctx.arms, 6))
    twists[:, 0] = 0.01
    _try(problems, "command(twists, dt_s)", lambda: robot.command(twists, ctx.dt_s))
    _try(problems, "hold()", robot.hold)
    after = _try(problems, "grippers() after a command", robot.grippers)
    if after is not None and not all(_finite(g.p) for g in after):
        problems.append("grippers() not finite after a command")
    w = _try(problems, "wrenches()", robot.wrenches)
    if w is not None and np.shape(w) != (ctx.arms, 6):
        problems.append(f"wrenches() has shape {np.shape(w)}, expected ({ctx.arms}, 6) or None")


def _check_perception(perception: Any, ctx: PluginContext, poses: list[Pose], problems: list[str]) -> None:
    frame = _try(problems, "read(0.0)", lambda: perception.read(0.0))
    if frame is None:
        return
    if not isinstance(frame, Frame):
        problems.append(f"read() returned {type(frame).__name__}, not dloctl.contracts.Frame")
        return
    if np.shape(frame.markers) != (len(ctx.marker_s), 3):
        problems.append(f"Frame.markers has shape {np.shape(frame.markers)}, expected ({len(ctx.marker_s)}, 3)")
    if not np.isfinite(frame.stamp_s):
        problems.append(f"Frame.stamp_s is not finite: {frame.stamp_s!r}")
    again = _try(problems, "read(dt)", lambda: perception.read(ctx.dt_s))
    if again is not None and again.seq < frame.seq:
        problems.append("Frame.seq decreased between reads")


def _scene_equilibrium(ctx: PluginContext, poses: list[Pose]) -> Any:
    """The model's equilibrium between the scene's end poses (the clamp and the arm with one arm)."""
    from dloctl.estimation import end_poses
    from dloctl.rod import solve_clamped_clamped

    start, end = end_poses(poses, ctx.arms, ctx.base_pose)
    return solve_clamped_clamped(ctx.model, (start.p, start.R), (end.p, end.R))


def _check_estimator(estimator: Any, ctx: PluginContext, poses: list[Pose], problems: list[str]) -> None:
    from dloctl.rod.ivp import plan_points, positions_at

    shape = _scene_equilibrium(ctx, poses)
    markers, _, _ = positions_at(ctx.model, shape.gamma0, plan_points(ctx.model, ctx.marker_s))
    frame = Frame(0.0, markers, 0)
    data = EstimatorInput(frame, np.zeros(markers.size), poses)
    g = _try(problems, "initialize()", lambda: estimator.initialize(data))
    if g is None:
        return
    if not all(_finite(v) for v in (g.p0, g.R0, g.n0, g.m0)):
        problems.append("initialize() returned a non-finite Γ̂0")
    pts, _, _ = positions_at(ctx.model, g, plan_points(ctx.model, ctx.marker_s))
    err = float(np.abs(pts - markers).max())
    if err > 1e-3 * ctx.model.length:  # markers generated by this very model: a consistent estimate fits them
        problems.append(f"initialize() does not reproduce markers of the model's own equilibrium ({err * 1e3:.2f} mm)")
    if isinstance(estimator, AdaptingEstimator) and not np.isfinite(estimator.model.length):
        problems.append("AdaptingEstimator.model is not a usable RodModel")
    nxt = _try(problems, "update()", lambda: estimator.update(EstimatorInput(frame, np.zeros(markers.size), poses, previous=g)))
    if nxt is not None and not all(_finite(v) for v in (nxt.p0, nxt.R0, nxt.n0, nxt.m0)):
        problems.append("update() returned a non-finite Γ̂0")


def _check_jacobian(jacobian: Any, ctx: PluginContext, poses: list[Pose], problems: list[str]) -> None:
    from dloctl.rod.ivp import plan_points

    shape = _scene_equilibrium(ctx, poses)
    n_c = len(ctx.marker_s)
    res = _try(problems, "compute()", lambda: jacobian.compute(ctx.model, shape.gamma0, plan_points(ctx.model, ctx.marker_s)))
    if res is None:
        return
    if not isinstance(res, JacobianResult):
        problems.append(f"compute() returned {type(res).__name__}, not JacobianResult")
        return
    if np.shape(res.J) != (3 * n_c, 12) or not _finite(res.J):
        problems.append(f"JacobianResult.J must be finite ({3 * n_c}, 12), got shape {np.shape(res.J)}")
    if np.shape(jacobian.mask) != (12,) or np.asarray(jacobian.mask).dtype != bool:
        problems.append("Jacobian.mask must be a (12,) bool array")
    elif np.any(res.J[:, ~np.asarray(jacobian.mask)] != 0):
        problems.append("masked columns of J are not zero")
    if res.J_end is not None and (np.shape(res.J_end) != (6, 12) or not _finite(res.J_end)):
        problems.append("JacobianResult.J_end must be finite (6, 12) or None")
    if isinstance(jacobian, SensitivityJacobian):
        _check_sensitivities(jacobian, ctx, shape.gamma0, res, problems)


def _check_sensitivities(jacobian: Any, ctx: PluginContext, gamma0: Any, res: JacobianResult, problems: list[str]) -> None:
    """A SensitivityJacobian's ``compute_with``: the same Jacobian as ``compute``, and the columns of two
    directions it can be checked on without a model derivative: one with no forcing that starts along the
    first free wrench component (its columns are J's column of it) and one with zero everything (zero
    columns)."""
    from dloctl.rod.ivp import plan_points

    pieces = ctx.model.breaks.size - 1
    free = [c for c in range(6, 12) if bool(np.asarray(res.mask)[c])]  # a wrench column J carries (the mask may fix some)
    k = free[0] if free else None
    initial = np.zeros((12, 2))
    if k is not None:
        initial[k, 0] = 1.0
    dirs = ParameterDirections(np.zeros((2, pieces, 9)), initial)
    got = _try(problems, "compute_with()", lambda: jacobian.compute_with(ctx.model, gamma0, plan_points(ctx.model, ctx.marker_s), dirs))
    if got is None:
        return
    cols = got.parameters if isinstance(got, JacobianResult) else None
    if cols is None:
        problems.append("compute_with() returned no JacobianResult.parameters")
        return
    if not (np.allclose(got.J, res.J, rtol=1e-9, atol=0.0) and (got.J_end is None) == (res.J_end is None)):
        problems.append("compute_with() gives another Jacobian than compute() at the same Γ0")
    n_y = res.J.shape[0]
    if np.shape(cols.J) != (n_y, 2) or np.shape(cols.J_end) != (6, 2) or not (_finite(cols.J) and _finite(cols.J_end)):
        problems.append(f"ParameterColumns.J must be finite ({n_y}, 2) and J_end (6, 2), got {np.shape(cols.J)}, {np.shape(cols.J_end)}")
        return
    if (k is not None and not np.allclose(cols.J[:, 0], res.model_J[:, k], rtol=1e-9, atol=1e-12)) or np.any(cols.J[:, 1] != 0.0):
        problems.append("ParameterColumns.J is not the sensitivity of its directions (a direction along a free wrench "
                        "component must give J's column of it)")
    # the second set of points (the trace's whole rod): the model's positions there
    from dloctl.rod.ivp import positions_at

    at = plan_points(ctx.model, np.linspace(0.0, ctx.model.length, 7)[::-1].copy())
    drawn = _try(problems, "compute_with(shape=...)", lambda: jacobian.compute_with(
        ctx.model, gamma0, plan_points(ctx.model, ctx.marker_s), dirs, shape=at))
    ref = positions_at(ctx.model, gamma0, at)[0]
    pts = drawn.shape_points if isinstance(drawn, JacobianResult) else None
    if drawn is not None and not (pts is not None and np.shape(pts) == ref.shape and np.allclose(pts, ref, rtol=1e-9, atol=1e-12)):
        problems.append("compute_with(shape=plan) must give JacobianResult.shape_points, the model's positions at the "
                        f"plan's points ({ref.shape}, in the plan's order), got {None if pts is None else np.shape(pts)}")


def format_report(group: str, name: str, problems: list[str]) -> str:
    """One line per problem, or the verdict line."""
    if not problems:
        return f"{group} plugin {name!r}: conformant"
    return "\n".join([f"{group} plugin {name!r}: {len(problems)} problem(s)"] + [f"  - {p}" for p in problems])


def main_check(spec: str, extra: list[str]) -> tuple[int, str]:
    """``group=name [group.params.key=value ...]`` → (exit code, report) for the CLI."""
    group, eq, name = spec.partition("=")
    if not eq or group not in GROUP_PROTOCOLS:
        raise DloctlError(f"check-plugin needs GROUP=NAME with GROUP one of {', '.join(GROUP_PROTOCOLS)}, got {spec!r}")
    params: dict[str, Any] = {}
    arms = 2
    open_device = False
    for item in extra:
        key, eq, value = item.partition("=")
        if key == "arms" and eq:
            if value not in ("1", "2"):
                raise DloctlError(f"check-plugin: arms must be 1 or 2, got {value!r}")
            arms = int(value)
        elif key == "open" and eq:
            if value not in ("0", "1"):
                raise DloctlError(f"check-plugin: open must be 0 or 1 (1: open the device and exercise it), got {value!r}")
            open_device = value == "1"
        elif key.startswith(f"{group}.params.") and eq:
            import yaml

            params[key.split(".", 2)[2]] = yaml.safe_load(value)
        else:
            raise DloctlError(f"check-plugin: unexpected argument {item!r}; give {group}.params.KEY=VALUE, arms=1|2 or open=0|1")
    problems = check_plugin(group, name, params, arms=arms, open_device=open_device)
    return (0 if not problems else 3), format_report(group, name, problems)
