"""The ``dloctl`` command: ``run``, ``sweep``, ``report``, ``monitor``, ``plugins``.

Exit codes: 0 converged / success, 3 trial not converged (timeout, stall, safety stop, or an error of
the run itself such as a full disk mid-run), 2 usage or config error (one line, before anything moves:
a bad key or value, an unusable or busy run directory), 130 interrupted (SIGINT / Ctrl-C or SIGTERM:
the arms are stopped and summary.json says ``interrupted`` and which signal), 1 internal error (a bug:
a traceback is printed).
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Any

from dloctl import commands, services
from dloctl.commands import Command
from dloctl.services import (  # re-exported: the CLI's public names
    _RESULT,
    CONF_PACKAGE,
    CONFIG_GROUPS,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    EXIT_USAGE,
    PLUGIN_GROUPS,
    _interrupt_reason,
    check_overrides,
    fail,
    group_options,
    is_sweep,
    rewrite_overrides,
    run_job,
)


def _tui_runner(trial: Any) -> Any:
    """``ui=tui``: the trial under the Textual app (imported only when a trial uses it)."""
    from dloctl.tui.app import run_trial_with_tui

    return run_trial_with_tui(trial)


services.UI_RUNNERS.setdefault("tui", _tui_runner)

__all__ = ["main", "run_job", "run_help", "EXIT_OK", "EXIT_NOT_CONVERGED", "EXIT_USAGE", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "TUI_KEYS", "COMMON_KEYS"]


USAGE = """usage: dloctl <command> [options] [key=value ...]

commands:
  run       run one trial                 dloctl run object=steel_cable task=biarm [seed=N] [ui=tui] [overrides]
  sweep     run a battery of trials       dloctl sweep battery=biarm35 object=steel_cable
  report    tables and figures of sweeps  dloctl report runs/sweeps/<sweep> [more sweeps ...]
  monitor   watch a run or a sweep live   dloctl monitor [RUN_DIR | BAG]
  plugins   list installed plugins        dloctl plugins
  check-plugin  conformance of a plugin   dloctl check-plugin robot=myrobot [robot.params.key=value ...] [arms=1]
  mocap     Motive (NatNet) emulator      dloctl mocap serve [options]
  capture-target  teach a target shape   dloctl capture-target OUT.json [perception.params.key=value ...] (writes dloctl.target/1 JSON)
  export    a run's trace as a ROS bag    dloctl export RUN_DIR [--storage mcap|sqlite3|rosbag1]
  replay    re-run the loop on a record   dloctl replay BAG_OR_RUN [estimator=... jacobian=... controller...]
  twin      a simulated cell on loopback  dloctl twin object=steel_cable task=biarm seed=3 [faults]
  calibrate robot-world / hand-eye        dloctl calibrate robot=franka perception=optitrack ... OUT.yaml

options:
  --version   print dloctl's version
  <command> --help   help on one command (dloctl run --help: groups, keys, TUI keys, exit codes)
"""

PLUGINS_USAGE = """usage: dloctl plugins

Lists the installed plugins of each entry-point group (dloctl.perception, dloctl.estimator,
dloctl.jacobian, dloctl.robot) with the object each name points to and its distribution and version.
Nothing is imported: a broken plugin is listed and fails only when a run chooses it.
"""

# (binding key as in dloctl.tui.app.TrialApp.BINDINGS, how to type it, what it does). Kept here so that
# `dloctl run --help` does not import textual; tests/test_cli_help.py checks it against the app.
TUI_KEYS: tuple[tuple[str, str, str], ...] = (
    ("space", "space", "pause/resume"),
    ("s", "s", "safe stop"),
    ("plus,equals_sign", "+ or =", "K+"),
    ("minus", "-", "K-"),
    ("q", "q", "quit"),
    ("r", "r", "recover the arms (asks y/n)"),
    ("ctrl+c", "ctrl+c", "interrupt"),
    ("question_mark", "?", "keys"),
)

# (key, what it sets); tests/test_cli_help.py checks that every key exists in the composed config.
COMMON_KEYS: tuple[tuple[str, str], ...] = (
    ("seed", "fixes the random target, initial shape and sensor noise (integer >= 0)"),
    ("ui", "console (progress lines, default) | tui (terminal UI) | none (summary.json only)"),
    ("record", "a ROS bag of the run: auto (mcap under clock=realtime, none in simulation and sweeps) | mcap | sqlite3 | rosbag1 | none"),
    ("controller.gain", "K, the law's step per cycle"),
    ("controller.damping", "damping of the pseudo-inverse"),
    ("controller.dt_s", "control period [s]"),
    ("controller.translation_gain", "K_t [1/s]"),
    ("controller.rotation_gain", "K_a [1/s]"),
    ("controller.safety.max_speed_m_s", "speed limit of every gripper [m/s]"),
    ("controller.safety.max_angular_speed_rad_s", "angular speed limit [rad/s]"),
    ("controller.safety.max_accel_m_s2", "acceleration limit [m/s^2]"),
    ("controller.safety.workspace_min", "[x, y, z] lower corner of the allowed box [m]"),
    ("controller.safety.workspace_max", "[x, y, z] upper corner [m]"),
    ("controller.safety.separation_margin", "grippers at most L (1 - margin) apart"),
    ("controller.safety.sigma_min", "stability stop threshold"),
    ("controller.safety.stale_timeout_s", "stop when perception is older than this [s]"),
    ("task.timeout_s", "stop (not converged) after this long [s]"),
    ("task.tolerance_mm", "converged: mean error below this [mm] ..."),
    ("task.window", "... for this many iterations"),
    ("task.stall_s", "stop when the error has not improved for this long [s]"),
    ("task.max_iterations", "stop after this many iterations"),
    ("task.target", "random (attainable shape) | points (task.target_points=[[x,y,z],...]) | file (task.target_file=PATH)"),
    ("task.target_file", "a dloctl.target/1 JSON: a run's final_target.json, or `dloctl capture-target`'s file"),
    ("object.markers", "marker arclengths [m], e.g. [0.125,0.25,0.375]"),
    ("object.length", "the object's length [m]"),
    ("robot.params.<key>", "the robot plugin's parameters (checked against its Config)"),
    ("estimator.params.<key>", "the estimator plugin's parameters (likewise perception, jacobian)"),
    ("hydra.run.dir", "the run directory (default runs/<date>/<time>_<object>_<task>_s<seed>)"),
)

EXIT_CODES_HELP = """exit codes:
  0    converged
  3    not converged: timeout, stall, safety stop (summary.json says which), or the run failed mid-way
  2    usage or config error, unusable or busy run directory (one line, nothing has moved)
  130  interrupted by Ctrl-C (SIGINT) or SIGTERM: the arms are stopped, summary.json says "interrupted"
  1    internal error (a bug; a traceback is printed)"""


def run_help() -> str:
    """The text of ``dloctl run --help`` (groups and options from conf/ and the installed plugins)."""
    from dloctl.registry import available

    lines = [
        "usage: dloctl run [group=option ...] [key=value ...]",
        "",
        "Runs one trial and writes runs/<date>/<time>_<object>_<task>_s<seed>/ (config.yaml, setup.json,",
        "trace.jsonl, summary.json, shapes.json). Arguments are Hydra overrides, key=value only: flags other",
        "than -h/--help (Hydra's --cfg, --info, -m/--multirun, ...) are refused; the resolved config is",
        "written to the run dir as config.yaml, and batteries are `dloctl sweep`.",
        "",
        "config groups (group=option; plugins by their registered name, `dloctl plugins` lists them):",
    ]
    for group in CONFIG_GROUPS:
        options = {o for o in group_options(group) if not o.startswith("_")}
        if group in PLUGIN_GROUPS:
            options |= {name for name in available(group) if not name.startswith("_")}
        lines.append(f"  {group:11s} {', '.join(sorted(options))}")
    lines += ["", "common keys (key=value; every key of conf/ can be set the same way):"]
    width = max(len(k) for k, _ in COMMON_KEYS)
    lines += [f"  {key:{width}s}  {what}" for key, what in COMMON_KEYS]
    lines += ["", "terminal UI keys (ui=tui):"]
    lines += [f"  {typed:8s} {what}" for _, typed, what in TUI_KEYS]
    lines += ["  (q safe-stops a running trial and quits when it has ended; ctrl+c ends it as interrupted)"]
    lines += ["", EXIT_CODES_HELP, "", "examples:",
              "  dloctl run object=steel_cable task=biarm seed=7",
              "  dloctl run object=sheathed_cable task=single_arm jacobian=fd_masked ui=tui",
              "  dloctl run controller.gain=0.2 task.timeout_s=10 ui=none",
              "  dloctl run task.target=file task.target_file=runs/<date>/<run>/final_target.json   # reach a saved shape again"]
    return "\n".join(lines)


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


def _refuse_flags(args: list[str]) -> None:
    """``dloctl run`` takes key=value overrides only: Hydra's own flags and sweep values are refused with one line.

    (``--cfg job`` would print the config and run nothing, ``-m`` would start a sweep without the
    sweep's bookkeeping, ``--run``/``--info``/``--shell-completion`` mean nothing to a trial.)
    """
    from dloctl.errors import ConfigError

    for arg in args:
        if arg.startswith("-"):
            flag = arg.split("=", 1)[0]
            hint = {"-m": "batteries are `dloctl sweep`", "--multirun": "batteries are `dloctl sweep`",
                    "--cfg": "the resolved config is written to the run dir as config.yaml"}.get(flag, "")
            raise ConfigError(f"dloctl run takes key=value arguments only, not the option {flag!r}" + (f" ({hint})" if hint else "")
                              + "; see dloctl run --help")
        key, eq, value = arg.partition("=")
        if eq and is_sweep(value):
            raise ConfigError(f"{key}={value} is a sweep, but dloctl run runs one trial: give one value (a list is {key}=[a,b]; "
                              "batteries are `dloctl sweep`)")


def _run_dir_of(args: list[str]) -> Path:
    """The run directory Hydra will create for ``args`` (its ``${now:}`` resolved now: same length and parents)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=CONF_PACKAGE, version_base="1.3"):
            cfg = compose(config_name="config", overrides=[a for a in args if not a.startswith("-")], return_hydra_config=True)
        return Path(str(OmegaConf.select(cfg, "hydra.run.dir")))
    finally:
        GlobalHydra.instance().clear()


def check_run_dir(args: list[str]) -> None:
    """Before Hydra creates the run dir: refuse one that cannot be created or is owned by a live run
    (Hydra would otherwise fail with a traceback, or overwrite the owner's .hydra/ files). Raises ConfigError."""
    from dloctl.loop.rundir import check_creatable, check_free

    run_dir = _run_dir_of(args)
    check_creatable(run_dir)
    if run_dir.is_dir():
        check_free(run_dir)


def cmd_run(args: list[str]) -> int:
    from dloctl.errors import DloctlError

    if any(a in ("-h", "--help") for a in args):
        print(run_help())
        return EXIT_OK
    try:
        _refuse_flags(args)
        args = rewrite_overrides(args)
        check_overrides(args)
        check_run_choices(args)
        check_run_dir(args)
    except DloctlError as err:
        return fail(str(err))
    return hydra_entry(args)


def check_run_choices(args: list[str]) -> None:
    """What a trial needs of where it runs, refused with one line before Hydra creates the run dir: the
    robot's needs (:func:`dloctl.config.validate_robot_choice`: robot=franka without its arms, real arms
    with the simulation's defaults) and ``ui=tui`` without a terminal on stdin and stdout (the app could
    neither draw nor read keys, and would stay open after the trial). Raises ConfigError."""
    from dloctl.config import compose_config, validate_robot_choice
    from dloctl.errors import ConfigError

    _, rc = compose_config([a for a in args if not a.startswith(("hydra", "-"))])
    validate_robot_choice(rc)
    if rc.ui == "tui" and not (sys.stdin.isatty() and sys.stdout.isatty()):
        raise ConfigError("ui=tui needs a terminal (stdin and stdout are not one here); use ui=console or ui=none, "
                          "and follow the run with dloctl monitor")


def cmd_plugins(args: list[str]) -> int:
    from dloctl.contracts import GROUPS
    from dloctl.registry import available

    if any(a in ("-h", "--help") for a in args):
        print(PLUGINS_USAGE)
        return EXIT_OK
    if args:
        return fail(f"dloctl plugins takes no arguments, got {args[0]!r}")
    for group in GROUPS:
        print(f"dloctl.{group}")
        plugins = available(group)
        if not plugins:
            print("  (none installed)")
        for info in plugins.values():
            print(f"  {info.name:14s} {info.value:55s} [{info.distribution} {info.version}]")
    return EXIT_OK


CHECK_USAGE = """usage: dloctl check-plugin GROUP=NAME [GROUP.params.KEY=VALUE ...] [arms=1|2]

Builds the plugin as a trial does and runs the conformance checks of dloctl.conformance (Config
defaults in their declared ranges, no I/O at construction, the group's Protocol and declared
capabilities, stop()/close() idempotent, shapes and finiteness of what it returns). Hardware plugins
are checked up to open(). Exit 0: conformant; 3: problems (one per line); 2: usage or config error, as
`dloctl run` says it (one line: a plugin that is not installed, a parameter its Config refuses).
"""


def cmd_check_plugin(args: list[str]) -> int:
    from dloctl.conformance import main_check

    if not args or any(a in ("-h", "--help") for a in args):
        print(CHECK_USAGE)
        return EXIT_OK if args else EXIT_USAGE
    _check_plugin_args(args[0], args[1:])
    code, report = main_check(args[0], args[1:])
    print(report)
    return EXIT_OK if code == 0 else EXIT_NOT_CONVERGED


def _check_plugin_args(spec: str, extra: list[str]) -> None:
    """What ``dloctl run`` refuses as a usage or config error (exit 2) is refused here the same way, not
    reported as a conformance problem (exit 3): a plugin name that is not installed, and a parameter the
    plugin's Config refuses. Defaults that fail their own ranges, a plugin that does not import, and a
    constructor that raises stay conformance problems. Raises ConfigError."""
    import yaml

    from dloctl import registry
    from dloctl.contracts import GROUP_PROTOCOLS
    from dloctl.errors import ConfigError, DloctlError

    group, eq, name = spec.partition("=")
    if not eq or group not in GROUP_PROTOCOLS:
        return  # main_check's own message
    installed = registry.available(group)
    if name not in installed:
        raise ConfigError(f"unknown {group} {name!r}; valid: {', '.join(installed) or 'none installed'}")
    params: dict[str, Any] = {}
    for item in extra:
        key, eq, value = item.partition("=")
        if eq and key.startswith(f"{group}.params."):
            try:
                params[key.split(".", 2)[2]] = yaml.safe_load(value)
            except yaml.YAMLError:
                raise ConfigError(f"{key}={value}: not a value (YAML)") from None
    if not params:
        return
    try:
        cls = registry.load_class(group, name)
        registry.validate_params(group, name, cls, {})
    except DloctlError:
        return  # the plugin's own fault: the conformance report says which
    registry.validate_params(group, name, cls, params)


# the commands that live in this module; the others are found by dloctl.commands (built-ins, then plugins)
OWN_COMMANDS: dict[str, Command] = {
    "run": cmd_run,
    "plugins": cmd_plugins,
    "check-plugin": cmd_check_plugin,
}


def command_names() -> list[str]:
    """Every command ``dloctl`` takes: its own, the built-ins, then the installed plugin commands."""
    return [*OWN_COMMANDS, *commands.BUILTIN, *commands.plugin_commands(tuple(OWN_COMMANDS))]


def usage() -> str:
    """The text of ``dloctl --help``: :data:`USAGE`, with the installed plugin commands (entry-point group
    ``dloctl.command``, listed from metadata: none is imported) after the built-in ones."""
    plugins = commands.plugin_commands(tuple(OWN_COMMANDS))
    if not plugins:
        return USAGE
    lines = [f"  {name:9s} plugin command {info.value} [{info.distribution} {info.version}]   dloctl {name} --help"
             for name, info in plugins.items()]
    head, sep, tail = USAGE.partition("\n\noptions:")
    return "\n".join([head, *lines]) + sep + tail


def _command(name: str) -> Command:
    return OWN_COMMANDS[name] if name in OWN_COMMANDS else commands.load(name)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("HYDRA_FULL_ERROR", "0")
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return EXIT_OK if args else EXIT_USAGE
    if args[0] in ("--version", "-V"):
        print(f"dloctl {version()}")
        return EXIT_OK
    cmd, rest = args[0], args[1:]
    names = command_names()
    if cmd not in names:
        return fail(f"unknown command {cmd!r}; valid: {', '.join(names)}")
    from dloctl.errors import DloctlError
    from dloctl.signals import signals_as_interrupt

    # for `run`, SIGTERM is Ctrl-C from here: an interrupt while starting up is one line and exit 130
    # (the other commands keep their own signal handling)
    with signals_as_interrupt() if cmd == "run" else contextlib.nullcontext():
        try:
            return _command(cmd)(rest)
        except DloctlError as err:
            return fail(str(err))
        except KeyboardInterrupt:
            return fail(_interrupt_reason(), EXIT_INTERRUPTED)


def version() -> str:
    """dloctl's installed version (``importlib.metadata``), or ``unknown`` when run from a bare checkout."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("dloctl")
    except PackageNotFoundError:
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
