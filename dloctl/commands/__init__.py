"""The commands layer: where every ``dloctl <command>`` is found (docs/architecture.md).

Three kinds, all returning the process exit code from ``main(args: list[str]) -> int``-like callables:

- ``run``, ``plugins``, ``check-plugin`` live in :mod:`dloctl.cli` itself (the top layer);
- the built-in commands of :data:`BUILTIN`, each ``"module:function"``, imported only when it runs
  (``dloctl --help`` imports none of them). Their modules sit in this package when the package they
  serve lies below :mod:`dloctl.services` (:mod:`dloctl.commands.bag` for the bag package,
  :mod:`dloctl.commands.mocap` for natnet), or in their own package when that package is itself an
  application above services (sweep, tui, twin);
- plugin commands, registered by any installed distribution in the entry-point group
  ``dloctl.command`` (:data:`GROUP`), e.g. ``recover = dloctl_plugins.robots.franka_cli:recover_main``:
  the core names no plugin. Listing them reads metadata only; a built-in's name cannot be taken.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib import metadata
from typing import Any

from dloctl.errors import PluginError
from dloctl.registry import PluginInfo

__all__ = ["GROUP", "BUILTIN", "Command", "plugin_commands", "load"]

GROUP = "dloctl.command"

Command = Callable[[list[str]], int]

# name -> "module:function", in the order `dloctl --help` lists them
BUILTIN: dict[str, str] = {
    "sweep": "dloctl.sweep.cli:main",
    "report": "dloctl.sweep.report_cli:main",
    "monitor": "dloctl.tui.monitor:main",
    "mocap": "dloctl.commands.mocap:mocap_main",
    "capture-target": "dloctl.commands.mocap:capture_target_main",
    "export": "dloctl.commands.bag:export_main",
    "replay": "dloctl.commands.bag:replay_main",
    "twin": "dloctl.twin.cli:twin_main",
    "calibrate": "dloctl.twin.calibrate:calibrate_main",
}


def plugin_commands(reserved: tuple[str, ...] = ()) -> dict[str, PluginInfo]:
    """Installed plugin commands by name (entry-point metadata only, nothing imported), sorted.

    A plugin command named like a built-in (:data:`BUILTIN`) or one of ``reserved`` (the CLI's own) is
    left out: the built-in always wins. The first distribution registering a name wins, as for plugins.
    """
    taken = set(BUILTIN) | set(reserved)
    out: dict[str, PluginInfo] = {}
    for ep in metadata.entry_points(group=GROUP):
        if ep.name in taken:
            continue
        dist = getattr(ep, "dist", None)
        out.setdefault(ep.name, PluginInfo("command", ep.name, ep.value, dist.name if dist else "?",
                                           dist.version if dist else "?"))
    return dict(sorted(out.items()))


def _import(value: str) -> Callable[..., Any]:
    """The object ``value`` (``"module:attr.path"``) names; TypeError when it is not callable."""
    module, _, attr = value.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    if not callable(obj):
        raise TypeError(f"{value} is not callable")
    return obj


def load(name: str) -> Command:
    """The callable of the built-in or plugin command ``name``; it returns the exit code.

    Raises PluginError when a plugin command fails to import (one line, its entry point named); a
    built-in that fails to import is a bug and raises as such. ``name`` must be a built-in or one of
    :func:`plugin_commands` (KeyError otherwise).
    """
    if name in BUILTIN:
        func = _import(BUILTIN[name])
    else:
        info = plugin_commands()[name]
        try:
            func = _import(info.value)
        except Exception as err:  # noqa: BLE001  # a broken third-party command must not end in a traceback
            raise PluginError(f"command {name!r} ({info.value}, from {info.distribution}) failed to import: {err}") from None

    def command(args: list[str]) -> int:
        return int(func(args))  # a command returns its exit code

    return command
