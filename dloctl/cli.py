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

__all__ = ["main", "run_job", "run_help", "EXIT_OK", "EXIT_NOT_CONVERGED", "EXIT_USAGE", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "TUI_KEYS", "COMMON_KEYS"]

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE, EXIT_NOT_CONVERGED = 0, 1, 2, 3
EXIT_INTERRUPTED = 130  # the shells' convention for death by SIGINT (128 + 2); also used for SIGTERM
CONF_PACKAGE = "dloctl_conf"  # same value as dloctl.config.CONF_PACKAGE (cli imports nothing heavy at start)
CONFIG_GROUPS = ("object", "task", "controller", "perception", "estimator", "jacobian", "robot")

USAGE = """usage: dloctl <command> [options] [key=value ...]

commands:
  run       run one trial                 dloctl run object=steel_cable task=biarm [seed=N] [ui=tui] [overrides]
  sweep     run a battery of trials       dloctl sweep battery=biarm35 object=steel_cable
  report    tables and figures of sweeps  dloctl report runs/sweeps/<sweep> [more sweeps ...]
  monitor   watch a run or a sweep live   dloctl monitor [RUN_DIR]
  plugins   list installed plugins        dloctl plugins
  check-plugin  conformance of a plugin   dloctl check-plugin robot=myrobot [robot.params.key=value ...] [arms=1]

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
    ("ctrl+c", "ctrl+c", "interrupt"),
    ("question_mark", "?", "keys"),
)

# (key, what it sets); tests/test_cli_help.py checks that every key exists in the composed config.
COMMON_KEYS: tuple[tuple[str, str], ...] = (
    ("seed", "fixes the random target, initial shape and sensor noise (integer >= 0)"),
    ("ui", "console (progress lines, default) | tui (terminal UI) | none (summary.json only)"),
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
    ("task.target", "random (attainable shape) | points (task.target_points=[[x,y,z],...])"),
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
              "  dloctl run controller.gain=0.2 task.timeout_s=10 ui=none"]
    return "\n".join(lines)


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


def _exit_code(status: str, has_traceback: bool) -> int:
    if status == "interrupted":
        return EXIT_INTERRUPTED
    if status == "error" and has_traceback:
        return EXIT_INTERNAL
    return EXIT_OK if status == "converged" else EXIT_NOT_CONVERGED


def run_job(cfg: Any) -> int:
    """Hydra task function body: one trial in the Hydra run dir (public: the sweep jobs call it).

    Before anything is built: the run dir must be writable and not owned by another live process
    (``RunDirLock``, held until the trial has ended), else one line and exit 2. SIGINT and SIGTERM raise
    ``KeyboardInterrupt`` while it runs (``dloctl.loop.rundir.signals_as_interrupt``); the trial turns it
    into an ``interrupted`` summary, and if the interrupt escapes anyway (during set-up, or from the TUI's
    thread) this writes summary.json with status ``interrupted`` itself. Returns the exit code.
    """
    from hydra.core.hydra_config import HydraConfig

    from dloctl.errors import DloctlError
    from dloctl.loop.rundir import RunDirLock, check_writable, signals_as_interrupt

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with signals_as_interrupt():
        try:
            check_writable(run_dir)
            lock = RunDirLock(run_dir).acquire()
        except DloctlError as err:
            print(f"dloctl: error: {err}", file=sys.stderr)
            _RESULT["code"] = EXIT_USAGE
            return EXIT_USAGE
        except KeyboardInterrupt:
            _RESULT["code"] = EXIT_INTERRUPTED
            return _fail(_interrupt_reason(), EXIT_INTERRUPTED)
        try:
            code = _run_locked(cfg, run_dir)
        finally:
            lock.release()
    _RESULT["code"] = code
    return code


def _interrupt_reason() -> str:
    from dloctl.loop.rundir import interrupt_reason

    return interrupt_reason()


def _run_locked(cfg: Any, run_dir: Path) -> int:
    """``run_job`` once the run dir is ours: build, run, map the summary to an exit code."""
    from omegaconf import OmegaConf

    from dloctl.config import RunConfig
    from dloctl.errors import DloctlError
    from dloctl.loop.records import TrialSummary
    from dloctl.loop.rundir import atomic_write_text, last_signal
    from dloctl.loop.sinks import ConsoleSink, RunWriter

    nan = float("nan")
    writer: RunWriter | None = None
    trial: Any = None
    try:
        cfg.run_dir = str(run_dir)
        writer = RunWriter(run_dir)
        try:
            atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
            from dloctl.loop.runner import build_trial

            rc: RunConfig = OmegaConf.to_object(cfg)  # type: ignore[assignment]  # schema is RunConfig
            sinks: list[Any] = [writer]
            if rc.ui == "console":
                sinks.append(ConsoleSink())
            elif rc.ui not in ("tui", "none"):
                raise DloctlError(f"ui must be console, tui or none, got {rc.ui!r}")
            trial = build_trial(rc, sinks)
        except DloctlError as err:
            with contextlib.suppress(DloctlError):  # the disk may be what failed; the line below says why
                writer.on_end(TrialSummary("error", str(err), 0, nan, nan, nan, None, 0.0, 0.0))
            return _fail(str(err))
        if rc.ui == "tui":
            from dloctl.tui.app import run_trial_with_tui

            summary = run_trial_with_tui(trial)
            if last_signal() is not None and summary.status != "interrupted":
                # the signal's KeyboardInterrupt hit Textual's loop in this thread, which closed the app
                # and so ended the trial as "the terminal UI closed": it was an interrupt
                summary = _write_interrupted(writer, cfg, run_dir)
        else:
            summary = trial.run()
    except KeyboardInterrupt:
        _stop_arms(trial)
        _write_interrupted(writer, cfg, run_dir)
        return _fail(_interrupt_reason(), EXIT_INTERRUPTED)
    except DloctlError as err:  # e.g. a RunWriteError the trial could not record (disk full mid-run)
        _stop_arms(trial)
        return _fail(str(err), EXIT_NOT_CONVERGED)
    if summary.status == "error" and summary.traceback:
        print(summary.traceback, file=sys.stderr)
    elif summary.status == "error":
        print(f"dloctl: error: {summary.reason}", file=sys.stderr)
    elif summary.status == "interrupted":
        print(f"dloctl: {summary.reason or _interrupt_reason()}", file=sys.stderr)
    return _exit_code(summary.status, bool(summary.traceback))


def _stop_arms(trial: Any) -> None:
    """Best effort: the trial normally stops its arms itself; ``stop()`` is idempotent by contract."""
    robot = getattr(getattr(trial, "plugins", None), "robot", None)
    if robot is not None:
        with contextlib.suppress(Exception):
            robot.stop()


def _write_interrupted(writer: Any, cfg: Any, run_dir: Path) -> Any:
    """summary.json with status ``interrupted`` after an interrupt escaped the trial.

    If the trial had already written its summary (the TUI's thread ends the trial when the app is torn
    down), its figures are kept and only status and reason change; otherwise the summary counts the
    trace's complete lines as iterations. Best effort: a failing disk must not hide the interrupt.
    Returns the summary (a ``TrialSummary``).
    """
    import dataclasses

    from omegaconf import OmegaConf

    from dloctl.errors import DloctlError
    from dloctl.loop.records import TrialSummary
    from dloctl.loop.sinks import RunWriter

    nan = float("nan")
    reason = _interrupt_reason()
    writer = writer if writer is not None else RunWriter(run_dir)
    previous = writer.last_summary
    if previous is not None:
        summary = dataclasses.replace(previous, status="interrupted", reason=f"{reason} ({previous.status}: {previous.reason})" if previous.reason else reason)
    else:
        def get(key: str, default: Any) -> Any:
            with contextlib.suppress(Exception):  # the config itself may be incomplete
                return OmegaConf.select(cfg, key, default=default)
            return default

        summary = TrialSummary("interrupted", reason, writer.lines_written, nan, nan, nan, None, 0.0, 0.0,
                               object=str(get("object.name", "")), task=str(get("task.name", "")), seed=int(get("seed", 0)))
    with contextlib.suppress(DloctlError, OSError):
        writer.on_end(summary)
    return summary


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
        check_run_dir(args)
    except DloctlError as err:
        return _fail(str(err))
    return hydra_entry(args)


def cmd_plugins(args: list[str]) -> int:
    from dloctl.contracts import GROUPS
    from dloctl.registry import available

    if any(a in ("-h", "--help") for a in args):
        print(PLUGINS_USAGE)
        return EXIT_OK
    if args:
        return _fail(f"dloctl plugins takes no arguments, got {args[0]!r}")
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
are checked up to open(). Exit 0: conformant; 3: problems (one per line); 2: usage error.
"""


def cmd_check_plugin(args: list[str]) -> int:
    from dloctl.conformance import main_check

    if not args or any(a in ("-h", "--help") for a in args):
        print(CHECK_USAGE)
        return EXIT_OK if args else EXIT_USAGE
    code, report = main_check(args[0], args[1:])
    print(report)
    return EXIT_OK if code == 0 else EXIT_NOT_CONVERGED


def _lazy(module: str, func: str):
    def runner(args: list[str]) -> int:
        import importlib

        mod = importlib.import_module(module)
        return int(getattr(mod, func)(args))

    return runner


COMMANDS = {
    "run": cmd_run,
    "plugins": cmd_plugins,
    "check-plugin": cmd_check_plugin,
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
    if args[0] in ("--version", "-V"):
        print(f"dloctl {version()}")
        return EXIT_OK
    cmd, rest = args[0], args[1:]
    if cmd not in COMMANDS:
        return _fail(f"unknown command {cmd!r}; valid: {', '.join(COMMANDS)}")
    from dloctl.errors import DloctlError
    from dloctl.loop.rundir import signals_as_interrupt

    # for `run`, SIGTERM is Ctrl-C from here: an interrupt while starting up is one line and exit 130
    # (the other commands keep their own signal handling)
    with signals_as_interrupt() if cmd == "run" else contextlib.nullcontext():
        try:
            return COMMANDS[cmd](rest)
        except DloctlError as err:
            return _fail(str(err))
        except KeyboardInterrupt:
            return _fail(_interrupt_reason(), EXIT_INTERRUPTED)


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
