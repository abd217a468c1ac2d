"""The ``dloctl`` command: ``run``, ``sweep``, ``report``, ``monitor``, ``plugins``.

Exit codes: 0 converged / success, 3 trial not converged (or safety stop), 2 usage or config error,
1 internal error (a bug: a traceback is printed).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "EXIT_OK", "EXIT_NOT_CONVERGED", "EXIT_USAGE", "EXIT_INTERNAL"]

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE, EXIT_NOT_CONVERGED = 0, 1, 2, 3
CONF_PACKAGE = "dloctl_conf"  # same value as dloctl.config.CONF_PACKAGE (cli imports nothing heavy at start)
CONFIG_GROUPS = ("object", "task", "controller", "perception", "estimator", "jacobian", "robot")

USAGE = """usage: dloctl <command> [options] [key=value ...]

commands:
  run       run one trial                 dloctl run object=steel_cable task=biarm [seed=N] [ui=tui] [overrides]
  sweep     run a battery of trials       dloctl sweep battery=biarm35 object=steel_cable
  report    tables and figures of sweeps  dloctl report runs/sweeps/<sweep> [more sweeps ...]
  monitor   watch a run or a sweep live   dloctl monitor [RUN_DIR]
  plugins   list installed plugins        dloctl plugins
"""


def _fail(message: str, code: int = EXIT_USAGE) -> int:
    print(f"dloctl: error: {message}", file=sys.stderr)
    return code


def conf_dir() -> Path:
    import dloctl_conf

    return Path(dloctl_conf.__path__[0])


def group_options(group: str) -> list[str]:
    return sorted(p.stem for p in (conf_dir() / group).glob("*.yaml"))


PLUGIN_GROUPS = ("perception", "estimator", "jacobian", "robot")


def is_sweep(value: str) -> bool:
    """True for Hydra sweep values: a top-level comma (``a,b``) or ``range(...)``/``choice(...)``."""
    if value.startswith(("range(", "choice(", "interval(", "glob(")):
        return True
    depth = 0
    for ch in value:
        depth += ch in "[{("
        depth -= ch in "]})"
        if ch == "," and depth == 0:
            return True
    return False


def first_of_sweep(value: str) -> str:
    if value.startswith("range("):
        return value[6:].split(",")[0].strip(" )")
    if value.startswith("choice("):
        return value[7:].split(",")[0].strip(" )")
    depth = 0
    for i, ch in enumerate(value):
        depth += ch in "[{("
        depth -= ch in "]})"
        if ch == "," and depth == 0:
            return value[:i]
    return value


def rewrite_overrides(overrides: list[str]) -> list[str]:
    """User-friendly overrides → Hydra overrides.

    - ``group.params.key=value`` for a plugin group becomes ``++group.params.key=value`` (plugin
      parameters are validated by the plugin's own Config, not by the YAML's keys);
    - ``group=name`` for an installed plugin without a YAML file becomes ``group=_plugin group.name=name``
      (third-party plugins need no config file of ours).
    """
    from dloctl.registry import available

    out: list[str] = []
    for item in overrides:
        key, eq, value = item.partition("=")
        bare = key.lstrip("+~")
        if eq and bare.split(".")[0] in PLUGIN_GROUPS and ".params." in bare and not key.startswith("++"):
            out.append("++" + bare + "=" + value)
            continue
        if eq and bare in PLUGIN_GROUPS and not is_sweep(value) and value not in group_options(bare) and value in available(bare):
            out += [f"{bare}=_plugin", f"{bare}.name={value}"]
            continue
        out.append(item)
    return out


def check_overrides(overrides: list[str]) -> None:
    """Refuse unknown group options and bad keys with one line, before Hydra prints its multi-line
    errors. Raises ConfigError."""
    from dloctl.config import compose_config
    from dloctl.errors import ConfigError

    plain = []
    for item in overrides:
        if item.startswith("hydra") or item.startswith("-"):
            continue
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"argument {item!r} is not key=value")
        if key.startswith("+") and ".params." not in key and key.lstrip("+").split(".")[0] in CONFIG_GROUPS[:3]:
            raise ConfigError(
                f"{key.lstrip('+')!r}: adding keys to {key.lstrip('+').split('.')[0]} is not allowed; "
                "its keys are fixed by the schema (check the spelling)"
            )
        key = key.lstrip("+~")
        if key in CONFIG_GROUPS and not is_sweep(value):
            valid = [v for v in group_options(key) if not v.startswith("_")]
            if value not in valid and value != "_plugin":
                if key in PLUGIN_GROUPS:
                    from dloctl.registry import available

                    valid = sorted(set(valid) | set(available(key)))
                raise ConfigError(f"unknown {key} {value!r}; valid: {', '.join(valid)}")
        plain.append(item)
    # sweeps (a,b,c) are checked per value by Hydra itself; here compose the first of each
    plain = [o if not is_sweep(o.partition("=")[2]) else o.partition("=")[0] + "=" + first_of_sweep(o.partition("=")[2]) for o in plain]
    compose_config(plain)


_RESULT: dict[str, Any] = {}


def run_job(cfg: Any) -> int:
    """Hydra task function body: one trial in the Hydra run dir (public: the sweep jobs call it)."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from dloctl.config import RunConfig
    from dloctl.errors import DloctlError
    from dloctl.loop.records import TrialSummary
    from dloctl.loop.runner import build_trial
    from dloctl.loop.sinks import ConsoleSink, RunWriter

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    cfg.run_dir = str(run_dir)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True), encoding="utf-8")
    writer = RunWriter(run_dir)
    try:
        rc: RunConfig = OmegaConf.to_object(cfg)  # type: ignore[assignment]  # schema is RunConfig
        sinks: list[Any] = [writer]
        if rc.ui == "console":
            sinks.append(ConsoleSink())
        elif rc.ui not in ("tui", "none"):
            raise DloctlError(f"ui must be console, tui or none, got {rc.ui!r}")
        trial = build_trial(rc, sinks)
    except DloctlError as err:
        writer.on_end(TrialSummary("error", str(err), 0, float("nan"), float("nan"), float("nan"), None, 0.0, 0.0))
        print(f"dloctl: error: {err}", file=sys.stderr)
        _RESULT["code"] = EXIT_USAGE
        return EXIT_USAGE
    if rc.ui == "tui":
        from dloctl.tui.app import run_trial_with_tui

        summary = run_trial_with_tui(trial)
    else:
        summary = trial.run()
    if summary.status == "error" and summary.traceback:
        print(summary.traceback, file=sys.stderr)
        code = EXIT_INTERNAL
    elif summary.status == "error":
        print(f"dloctl: error: {summary.reason}", file=sys.stderr)
        code = EXIT_NOT_CONVERGED
    else:
        code = EXIT_OK if summary.status == "converged" else EXIT_NOT_CONVERGED
    _RESULT["code"] = code
    return code


def hydra_entry(args: list[str], multirun: bool = False) -> int:
    """Run the Hydra app with ``args`` as its command line; returns our exit code."""
    import hydra

    from dloctl.config import register_schemas

    register_schemas()
    _RESULT.clear()

    @hydra.main(config_path=f"pkg://{CONF_PACKAGE}", config_name="config", version_base="1.3")
    def _app(cfg: Any) -> int:
        return run_job(cfg)

    argv = sys.argv
    sys.argv = ["dloctl"] + (["--multirun"] if multirun else []) + args
    try:
        _app()
    finally:
        sys.argv = argv
    return int(_RESULT.get("code", EXIT_INTERNAL))


def cmd_run(args: list[str]) -> int:
    from dloctl.errors import DloctlError

    if any(a in ("-h", "--help") for a in args):
        print(USAGE)
        for g in CONFIG_GROUPS:
            print(f"  {g:11s} {', '.join(group_options(g))}")
        return EXIT_OK
    try:
        args = rewrite_overrides(args)
        check_overrides(args)
    except DloctlError as err:
        return _fail(str(err))
    return hydra_entry(args)


def cmd_plugins(args: list[str]) -> int:
    from dloctl.contracts import GROUPS
    from dloctl.registry import available

    for group in GROUPS:
        print(f"dloctl.{group}")
        plugins = available(group)
        if not plugins:
            print("  (none installed)")
        for info in plugins.values():
            print(f"  {info.name:14s} {info.value:55s} [{info.distribution} {info.version}]")
    return EXIT_OK


def _lazy(module: str, func: str):
    def runner(args: list[str]) -> int:
        import importlib

        mod = importlib.import_module(module)
        return int(getattr(mod, func)(args))

    return runner


COMMANDS = {
    "run": cmd_run,
    "plugins": cmd_plugins,
    "sweep": _lazy("dloctl.sweep.cli", "main"),
    "report": _lazy("dloctl.sweep.report_cli", "main"),
    "monitor": _lazy("dloctl.tui.monitor", "main"),
}


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("HYDRA_FULL_ERROR", "0")
    if not args or args[0] in ("-h", "--help", "help"):
        print(USAGE)
        return EXIT_OK if args else EXIT_USAGE
    cmd, rest = args[0], args[1:]
    if cmd not in COMMANDS:
        return _fail(f"unknown command {cmd!r}; valid: {', '.join(COMMANDS)}")
    from dloctl.errors import DloctlError

    try:
        return COMMANDS[cmd](rest)
    except DloctlError as err:
        return _fail(str(err))
    except KeyboardInterrupt:
        return _fail("interrupted", EXIT_NOT_CONVERGED)


if __name__ == "__main__":
    sys.exit(main())
