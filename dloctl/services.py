"""Application services: what running a trial takes beyond the loop — overrides as a user types them,
their checks before anything moves, the config groups' options, and the Hydra task body that runs one
trial in its run directory (used by ``dloctl run`` and by every sweep job). The CLI and the sweep build
on this module; it imports neither.

Exit codes (:func:`run_job`): 0 converged, 3 not converged (timeout, stall, safety stop, or an error of
the run itself such as a full disk mid-run), 2 usage or config error, 130 interrupted, 1 internal error.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "EXIT_OK", "EXIT_INTERNAL", "EXIT_USAGE", "EXIT_NOT_CONVERGED", "EXIT_INTERRUPTED", "CONF_PACKAGE",
    "CONFIG_GROUPS", "PLUGIN_GROUPS", "conf_dir", "group_options", "is_sweep", "first_of_sweep",
    "rewrite_overrides", "check_overrides", "misspelt_key", "run_job", "fail",
]

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE, EXIT_NOT_CONVERGED = 0, 1, 2, 3
EXIT_INTERRUPTED = 130  # the shells' convention for death by SIGINT (128 + 2); also used for SIGTERM
CONF_PACKAGE = "dloctl_conf"  # same value as dloctl.config.CONF_PACKAGE (cli imports nothing heavy at start)
CONFIG_GROUPS = ("object", "task", "controller", "perception", "estimator", "jacobian", "robot", "preset")
GLOBAL_GROUPS = ("preset",)  # groups that set keys of other sections (package _global_): no node of their own
PLUGIN_GROUPS = ("perception", "estimator", "jacobian", "robot")


def fail(message: str, code: int = EXIT_USAGE) -> int:
    """Print ``dloctl: error: <message>`` on stderr; return ``code``."""
    print(f"dloctl: error: {message}", file=sys.stderr)
    return code


def conf_dir() -> Path:
    import dloctl_conf

    return Path(dloctl_conf.__path__[0])


def group_options(group: str) -> list[str]:
    return sorted(p.stem for p in (conf_dir() / group).glob("*.yaml"))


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
      (third-party plugins need no config file of ours);
    - ``viz=KIND`` becomes ``viz.kind=KIND`` (``viz`` is a section with ``host``, ``port``, ``rate_hz``;
      ``viz=foxglove`` is how a user switches the viewer on).
    """
    from dloctl.registry import available

    out: list[str] = []
    for item in overrides:
        key, eq, value = item.partition("=")
        bare = key.lstrip("+~")
        if eq and bare == "viz" and not key.startswith("~"):
            out.append("viz.kind=" + value)
            continue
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
    try:
        compose_config(plain)
    except ConfigError as err:
        # Hydra's answer to a misspelt key is "use +key=", which is then refused as an unknown key: say
        # which key is unknown and what it probably is instead
        misspelt = misspelt_key(plain)
        if misspelt is not None:
            raise ConfigError(misspelt) from None
        raise err from None


def misspelt_key(overrides: list[str]) -> str | None:
    """``"unknown key 'objet': did you mean 'object'?"`` for the first override whose key is not in the
    composed config (matched with difflib against the keys at the level where it leaves the config: the
    config groups and top-level keys, or a group's keys), None if every key exists. Plugin parameters
    (``group.params.*``) are left to the plugin's Config, which names its valid keys itself."""
    import difflib

    from omegaconf import DictConfig

    from dloctl.config import compose_config
    from dloctl.errors import ConfigError

    choices = [o for o in overrides if o.partition("=")[0].lstrip("+~") in CONFIG_GROUPS]
    cfg: Any = None
    for base in (choices, []):  # the groups as chosen (their keys), else the defaults
        with contextlib.suppress(ConfigError):
            cfg = compose_config(base)[0]
            break
    if cfg is None:
        return None
    for item in overrides:
        key = item.partition("=")[0].lstrip("+~")
        if key in GLOBAL_GROUPS:
            continue
        node, path = cfg, list[str]()
        for part in key.split("."):
            if not isinstance(node, DictConfig) or (path and path[-1] == "params" and len(path) == 2):
                break
            if part not in node:
                names = sorted({str(k) for k in node} | (set(CONFIG_GROUPS) if not path else set()))
                close = difflib.get_close_matches(part, names, n=1)
                where = ".".join(path)
                full = ".".join([*path, part])
                if close:
                    return f"unknown key {full!r}: did you mean {'.'.join([*path, close[0]])!r}?"
                return f"unknown key {full!r}; valid {'keys of ' + where if where else 'top-level keys'}: {', '.join(names)}"
            node, path = node[part], [*path, part]
    return None


_RESULT: dict[str, Any] = {}


def _exit_code(status: str, has_traceback: bool) -> int:
    if status == "interrupted":
        return EXIT_INTERRUPTED
    if status == "error" and has_traceback:
        return EXIT_INTERNAL
    return EXIT_OK if status == "converged" else EXIT_NOT_CONVERGED


# How a trial with a user interface runs: ui name -> callable(trial) -> TrialSummary. The layers above
# register theirs (dloctl.cli: ``tui``, the Textual app), so services never imports the TUI.
UI_RUNNERS: dict[str, Callable[[Any], Any]] = {}


def run_job(cfg: Any) -> int:
    """Hydra task function body: one trial in the Hydra run dir (public: the sweep jobs call it).

    Before anything is built: the run dir must be writable and not owned by another live process
    (``RunDirLock``, held until the trial has ended), else one line and exit 2. SIGINT and SIGTERM raise
    ``KeyboardInterrupt`` while it runs (``dloctl.signals.signals_as_interrupt``); the trial turns it
    into an ``interrupted`` summary, and if the interrupt escapes anyway (during set-up, or from the TUI's
    thread) this writes summary.json with status ``interrupted`` itself. Returns the exit code.
    """
    from hydra.core.hydra_config import HydraConfig

    from dloctl.errors import DloctlError
    from dloctl.loop.rundir import RunDirLock, check_writable
    from dloctl.signals import signals_as_interrupt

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
            return fail(_interrupt_reason(), EXIT_INTERRUPTED)
        try:
            code = _run_locked(cfg, run_dir)
        finally:
            lock.release()
    _RESULT["code"] = code
    return code


def _interrupt_reason() -> str:
    from dloctl.signals import interrupt_reason

    return interrupt_reason()


@dataclass
class _RunParts:
    """What :func:`_run_locked` has built so far, so that its clean-up closes whatever exists however
    the run ends: the run writer (a ``RunWriter`` that notes the trial's end), the trial, the bag sink
    (closed so nothing recorded is lost) and the viewer (its server stopped)."""

    writer: Any = None
    trial: Any = None
    bag: Any = None  # dloctl.bag.sink.BagSink
    viz: Any = None  # dloctl.viz.sink.FoxgloveSink (viz=foxglove)


def _run_locked(cfg: Any, run_dir: Path, extra_sinks: list[Any] | None = None) -> int:
    """``run_job`` once the run dir is ours: build (:func:`_build`), run (:func:`_run_trial`), map the
    summary to an exit code (:func:`_report_end`). An interrupt or an error the trial could not record
    becomes an ``interrupted`` summary or one line and its exit code. ``extra_sinks``: further sinks of
    the trial's records, after the run writer (``dloctl replay`` keeps the replayed records)."""
    from dloctl.errors import DloctlError
    from dloctl.signals import ended_before_signal, interrupted_by, signal_count

    signals0 = signal_count()
    parts = _RunParts()
    try:
        cfg.run_dir = str(run_dir)
        parts.writer = _ending_run_writer(run_dir)
        try:
            rc = _build(cfg, run_dir, parts, extra_sinks)
        except DloctlError as err:
            return _set_up_failed(err, parts.writer, signals0)
        summary = _run_trial(rc, cfg, run_dir, parts, signals0)
    except KeyboardInterrupt:
        _stop_arms(parts.trial)
        writer = parts.writer
        if writer is not None and writer.last_summary is not None and ended_before_signal(signals0):
            return _ended_then_interrupted(writer.last_summary)
        _write_interrupted(writer, cfg, run_dir)
        return fail(_interrupt_reason(), EXIT_INTERRUPTED)
    except DloctlError as err:  # e.g. a RunWriteError the trial could not record (disk full mid-run)
        _stop_arms(parts.trial)
        if interrupted_by(err, signals0):
            _write_interrupted(parts.writer, cfg, run_dir)
            return fail(_interrupt_reason(), EXIT_INTERRUPTED)
        return fail(str(err), EXIT_NOT_CONVERGED)
    except Exception as err:
        # an interrupt raised inside compiled code surfaces as SystemError: still an interrupt
        if not interrupted_by(err, signals0):
            raise
        _stop_arms(parts.trial)
        _write_interrupted(parts.writer, cfg, run_dir)
        return fail(_interrupt_reason(), EXIT_INTERRUPTED)
    finally:
        if parts.bag is not None:
            parts.bag.close()  # idempotent (the trial's end already closed it); drains what the loop queued
        if parts.viz is not None:
            parts.viz.close()  # idempotent: stops the server if the trial's end has not, prints what was streamed
    return _report_end(summary)


def _build(cfg: Any, run_dir: Path, parts: _RunParts, extra_sinks: list[Any] | None = None) -> Any:
    """Write config.yaml, choose the sinks (run writer, console, viewer, bag), warm up and build the
    trial into ``parts`` as each comes to exist. Returns the typed ``RunConfig``. Raises DloctlError
    (a bad ``ui``, a port in use, a failed build)."""
    from omegaconf import OmegaConf

    from dloctl.config import RunConfig
    from dloctl.errors import DloctlError
    from dloctl.loop.rundir import atomic_write_text
    from dloctl.loop.sinks import ConsoleSink

    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    from dloctl.loop.runner import build_trial

    rc: RunConfig = OmegaConf.to_object(cfg)  # type: ignore[assignment]  # schema is RunConfig
    sinks: list[Any] = [parts.writer, *(extra_sinks or ())]
    if rc.ui == "console":
        sinks.append(ConsoleSink())
    elif rc.ui not in ("tui", "none"):
        raise DloctlError(f"ui must be console, tui or none, got {rc.ui!r}")
    elif rc.ui == "tui" and "tui" not in UI_RUNNERS:
        raise DloctlError("ui=tui: no terminal UI registered in this process (the dloctl command registers it); use ui=console or ui=none")
    if rc.viz.kind != "none":  # the server starts here: a port in use is one line and exit 2, before anything moves
        from dloctl.viz.sink import sink_for_run as viz_for_run

        parts.viz = viz_for_run(rc.viz, run_dir)
        if parts.viz is not None:
            sinks.append(parts.viz)
    from dloctl.warmup import warm_up

    warm_up(rc)  # real-time trials: every numba kernel compiled or loaded before any device opens (one line on stderr)
    parts.trial = build_trial(rc, sinks)
    from dloctl.bag.sink import sink_for_run

    parts.bag = sink_for_run(rc.record, parts.trial.clock_kind, run_dir, OmegaConf.to_yaml(cfg, resolve=True))
    if parts.bag is not None:  # the trial's sinks are this list: the bag records from on_start on
        sinks.append(parts.bag)
    return rc


def _set_up_failed(err: Exception, writer: Any, signals0: int) -> int:
    """A DloctlError while building: an interrupt if the signal caused it (raises KeyboardInterrupt, e.g.
    a search cut short), else summary.json with status ``error`` (best effort) and one line, exit 2."""
    from dloctl.errors import DloctlError
    from dloctl.loop.records import TrialSummary
    from dloctl.signals import interrupted_by

    if interrupted_by(err, signals0):
        raise KeyboardInterrupt from err
    nan = float("nan")
    with contextlib.suppress(DloctlError):  # the disk may be what failed; the line below says why
        writer.on_end(TrialSummary("error", str(err), 0, nan, nan, nan, None, 0.0, 0.0))
    return fail(str(err))


def _run_trial(rc: Any, cfg: Any, run_dir: Path, parts: _RunParts, signals0: int) -> Any:
    """Run the built trial, in the terminal UI (``ui=tui``, then the console's summary line) or here.
    Returns its ``TrialSummary``."""
    from dloctl.loop.sinks import ConsoleSink
    from dloctl.signals import ended_before_signal, last_signal

    if rc.ui != "tui":
        return parts.trial.run()
    summary = UI_RUNNERS["tui"](parts.trial)
    if last_signal() is not None and summary.status != "interrupted" and not ended_before_signal(signals0):
        # a signal before the app's event loop took them over (or after it gave them back) raised
        # KeyboardInterrupt into Textual, which closed the app and so ended the trial as "the
        # terminal UI closed": it was an interrupt
        summary = _write_interrupted(parts.writer, cfg, run_dir)
    ConsoleSink().on_end(summary)  # the same line a console run ends with, once the UI has gone
    return summary


def _report_end(summary: Any) -> int:
    """The line an erroneous or interrupted trial ends with (stderr), and the exit code of its status."""
    if summary.status == "error" and summary.traceback:
        print(summary.traceback, file=sys.stderr)
    elif summary.status == "error":
        print(f"dloctl: error: {summary.reason}", file=sys.stderr)
    elif summary.status == "interrupted":
        print(f"dloctl: {summary.reason or _interrupt_reason()}", file=sys.stderr)
    return _exit_code(summary.status, bool(summary.traceback))


def _ended_then_interrupted(summary: Any) -> int:
    """A signal aborted the clean-up after the trial had ended by itself: its summary stays as written
    and the exit code is its (the README's exit codes follow summary.json)."""
    print(f"dloctl: interrupted during the clean-up after the trial had ended {summary.status}; summary.json kept as written",
          file=sys.stderr)
    return _exit_code(summary.status, bool(summary.traceback))


def _ending_run_writer(run_dir: Path) -> Any:
    """A ``RunWriter`` that tells :func:`dloctl.signals.note_trial_ended` once the trial's summary is
    written, so that a signal from then on does not rewrite it as ``interrupted``."""
    from dloctl.loop.sinks import RunWriter
    from dloctl.signals import note_trial_ended

    class EndingRunWriter(RunWriter):
        def on_end(self, summary: Any) -> None:
            super().on_end(summary)
            note_trial_ended()

    return EndingRunWriter(run_dir)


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
