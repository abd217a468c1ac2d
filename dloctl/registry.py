"""Plugin registry over ``importlib.metadata`` entry points.

Listing reads metadata only (no plugin is imported); loading by a name that is not installed raises a
PluginError that lists what is installed. A plugin's parameters are validated by merging them into
``OmegaConf.structured(Plugin.Config)``, so a misspelt key or a wrong type fails before anything moves,
with a message naming group, plugin and key.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Literal, overload

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dloctl.contracts import GROUP_PROTOCOLS, GROUPS, Estimator, Jacobian, Perception, PluginContext, Robot, missing_members
from dloctl.errors import ConfigError, PluginError
from dloctl.validation import check_dataclass

__all__ = ["PluginInfo", "available", "load_class", "validate_params", "build", "verify", "simulates"]


@dataclass(frozen=True)
class PluginInfo:
    group: str
    name: str
    value: str
    distribution: str
    version: str


def _group_name(group: str) -> str:
    if group not in GROUPS:
        raise PluginError(f"unknown plugin group {group!r}; valid groups: {', '.join(GROUPS)}")
    return f"dloctl.{group}"


# group -> (what the scan depended on, its entry points, the plugins by name): scanning the installed
# distributions' metadata costs ~0.1 s, and a trial looks plugins up a dozen times
_SCANS: dict[str, tuple[tuple[Any, ...], list[Any], dict[str, PluginInfo]]] = {}


def _path_state() -> tuple[Any, ...]:
    """What a scan of the entry points depends on: the metadata function, the import finders, sys.path and
    each entry's modification time (installing or removing a distribution changes its directory's; an
    entry_points.txt rewritten in place inside an existing distribution is not seen until one of these
    changes, as importlib.metadata's own path cache would not see it either)."""
    times: list[int | None] = []
    for entry in sys.path:
        try:
            times.append(os.stat(entry or ".").st_mtime_ns)
        except OSError:
            times.append(None)
    return (metadata.entry_points, tuple(map(id, sys.meta_path)), tuple(sys.path), tuple(times))


def _scan(group: str) -> tuple[list[Any], dict[str, PluginInfo]]:
    """The entry points of ``group`` and the plugins they name (the first of a name wins), scanned again
    only when :func:`_path_state` changed."""
    state = _path_state()
    hit = _SCANS.get(group)
    if hit is not None and hit[0] == state:
        return hit[1], hit[2]
    eps = list(metadata.entry_points(group=_group_name(group)))
    out: dict[str, PluginInfo] = {}
    for ep in eps:
        dist = getattr(ep, "dist", None)
        out.setdefault(
            ep.name,
            PluginInfo(group, ep.name, ep.value, dist.name if dist else "?", dist.version if dist else "?"),
        )
    infos = dict(sorted(out.items()))
    _SCANS[group] = (state, eps, infos)
    return eps, infos


def available(group: str) -> dict[str, PluginInfo]:
    """Installed plugins of ``group`` by name (metadata only, nothing imported)."""
    return dict(_scan(group)[1])


def load_class(group: str, name: str) -> type:
    """Import and return the class registered as ``name`` in ``group``."""
    eps, plugins = _scan(group)
    if name not in plugins:
        valid = ", ".join(plugins) or "none installed"
        raise PluginError(f"no {group} plugin named {name!r}; installed: {valid}")
    (ep,) = [e for e in eps if e.name == name][:1]
    try:
        cls = ep.load()
    except Exception as err:  # a broken third-party plugin must not take the CLI down with a traceback
        raise PluginError(f"{group} plugin {name!r} ({ep.value}) failed to import: {err}") from None
    if not dataclasses.is_dataclass(getattr(cls, "Config", None)):
        raise PluginError(f"{group} plugin {name!r} ({ep.value}) has no Config dataclass")
    return cls


def validate_params(group: str, name: str, cls: type, params: Any) -> Any:
    """Merge ``params`` into the plugin's Config schema, check every field's declared range
    (:mod:`dloctl.validation`) and return the Config instance. Raises ConfigError naming the key."""
    schema = OmegaConf.structured(cls.Config)  # type: ignore[attr-defined]  # checked in load_class
    if params is None:
        params = {}
    if not isinstance(params, (dict, DictConfig)):
        raise ConfigError(f"{group}.params for plugin {name!r} must be a mapping, got {params!r}")
    try:
        merged = OmegaConf.merge(schema, params)
        config = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or getattr(err, "key", None) or "?"
        valid = ", ".join(f.name for f in dataclasses.fields(cls.Config))  # type: ignore[attr-defined]  # checked in load_class
        msg = str(err).splitlines()[0]
        raise ConfigError(
            f"{group} plugin {name!r}: bad parameter {key!r}: {msg} (valid keys: {valid})"
        ) from None
    check_dataclass(config, f"{group}.params")  # declared ranges (undeclared numbers: finite)
    return config


@overload
def build(group: Literal["perception"], name: str, params: Any, context: PluginContext) -> Perception: ...
@overload
def build(group: Literal["estimator"], name: str, params: Any, context: PluginContext) -> Estimator: ...
@overload
def build(group: Literal["jacobian"], name: str, params: Any, context: PluginContext) -> Jacobian: ...
@overload
def build(group: Literal["robot"], name: str, params: Any, context: PluginContext) -> Robot: ...
@overload
def build(group: str, name: str, params: Any, context: PluginContext) -> Any: ...


def build(group: str, name: str, params: Any, context: PluginContext) -> Any:
    """Load, validate and construct plugin ``name`` of ``group``, and verify the object against the
    group's Protocol (:data:`dloctl.contracts.GROUP_PROTOCOLS`): a missing member is a PluginError
    naming the plugin and the member, raised before anything moves."""
    cls = load_class(group, name)
    config = validate_params(group, name, cls, params)
    try:
        plugin = cls(config, context)
    except (ConfigError, PluginError):
        raise
    except ValueError as err:  # a parameter the plugin refused itself
        raise ConfigError(f"{group} plugin {name!r}: {err}") from None
    verify(group, name, plugin)
    return plugin


def verify(group: str, name: str, plugin: Any, protocol: type | None = None) -> None:
    """Raise PluginError if ``plugin`` lacks a member of ``protocol`` (default: its group's)."""
    proto = protocol or GROUP_PROTOCOLS[group]
    missing = missing_members(plugin, proto)
    if missing:
        raise PluginError(
            f"{group} plugin {name!r} ({type(plugin).__module__}.{type(plugin).__qualname__}) does not satisfy "
            f"dloctl.contracts.{proto.__name__}: missing {', '.join(missing)}"
        )


def simulates(cls: type) -> bool:
    """Whether the robot plugin class ``cls`` simulates its object (declares
    :class:`dloctl.contracts.SimulatingRobot`'s method ``place``), known before it is built, so a run's
    config can be checked against it before anything connects. The protocol's ``world`` is an instance
    attribute, so only the method can be seen on the class; the loop's ``isinstance`` check on the built
    robot stays the authority."""
    return callable(getattr(cls, "place", None))
