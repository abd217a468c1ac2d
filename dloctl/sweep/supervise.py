"""Running a battery's trials as multiruns, so that a dead worker costs one trial, not the battery.

A trial's job catches every exception (:mod:`dloctl.sweep.job`), but a process killed outright (SIGKILL,
the OOM killer) writes nothing, and joblib then stops the whole multirun: loky kills its other workers
(their trials are cut short too) and the jobs not started never run. So the parent runs the trials in
rounds:

1. the pending trials, in parallel, at most CHUNK per multirun (one command line each);
2. when a multirun fails, each trial it left started but unfinished, with no live process writing it,
   runs again alone; the others that did not start go into a new parallel round;
3. a trial whose process dies while it runs alone is the one that killed its worker: its partial run is
   moved aside (``<trial>.partial-<n>``) and it gets an ``error`` summary "worker died: ...".

A multirun that fails without any trial dying (the launcher itself is broken) ends the rounds; its last
log lines are printed and the trials it did not run stay unfinished (exit 3, re-run to resume).

Before a trial runs again its directory is moved aside, so nothing is ever appended to a trace an earlier
process wrote; a directory some live process still owns (``.lock``) is never touched.
"""

from __future__ import annotations

import math
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from dloctl.errors import ConfigError
from dloctl.sweep.launch import PREFLIGHTED_ENV, log_tail, run_multirun
from dloctl.sweep.plan import TrialSpec, move_aside, trial_status

__all__ = ["CHUNK", "run_trials", "started", "died", "make_room", "record_worker_died", "record_error", "say", "ArgsFor"]

CHUNK = 1000  # trials per multirun: its +trial=a,b,... list stays far below Linux's 128 KiB per argument
ArgsFor = Callable[[list[TrialSpec]], list[str]]  # the multirun's command line for these trials


def started(trial_dir: Path) -> bool:
    """The trial's job began: Hydra made its output dir (``.hydra``) or the trial took its lock."""
    return any((trial_dir / f).exists() for f in (".hydra", ".lock", "setup.json", "trace.jsonl"))


def _busy(trial_dir: Path) -> str | None:
    """Why ``trial_dir`` may not be touched (a live process owns it), or None."""
    from dloctl.loop.rundir import RunDirBusy, check_free

    try:
        check_free(trial_dir)
    except RunDirBusy as err:
        return str(err)
    return None


def died(trial_dir: Path) -> bool:
    """Started, not finished, not interrupted, and no live process owns it: whatever ran it is gone."""
    from dloctl.sweep.validate import read_summary

    if not started(trial_dir) or trial_status(trial_dir) is not None:
        return False
    summary, _, _ = read_summary(trial_dir / "summary.json")
    if summary is not None and summary.status == "interrupted":
        return False  # stopped by a signal and said so: unfinished, runs again on the next resume
    return _busy(trial_dir) is None


def make_room(trial_dir: Path) -> Path | None:
    """Before a trial runs (again): move what an earlier, unfinished run left aside; returns where it
    went. Raises ConfigError (one line) when a live process still owns the directory."""
    if not trial_dir.exists():
        return None
    why = _busy(trial_dir)
    if why:
        raise ConfigError(f"{trial_dir.name} cannot be run again: {why}")
    return move_aside(trial_dir)


def _how(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"the multirun running it alone exited with code {code}"


def record_worker_died(trial_dir: Path, obj: str, spec: TrialSpec, code: int) -> str:
    """Move the dead trial's partial run aside and give the trial an ``error`` summary; returns the reason."""
    aside = make_room(trial_dir)
    kept = f"; what it wrote is in {aside.name}" if aside is not None else ""
    reason = f"worker died: the process running this trial ended without a summary ({_how(code)}){kept}"
    record_error(trial_dir, obj, spec, reason)
    return reason


def record_error(trial_dir: Path, obj: str, spec: TrialSpec, reason: str, task: str = "", clock: str = "sim") -> None:
    """Give a trial that did not run (or whose process died) an ``error`` summary saying ``reason``
    (``clock``: the clock it was to run on, so a real-time report counts it)."""
    from dloctl.loop.records import TrialSummary
    from dloctl.loop.rundir import atomic_write_text

    nan = math.nan
    summary = TrialSummary(
        status="error", reason=reason, iterations=0, final_mean_error_mm=nan, final_max_error_mm=nan,
        initial_mean_error_mm=nan, time_to_1mm_s=None, duration_s=0.0, wall_s=0.0, object=obj,
        task=task or str(spec.values.get("task.name", "")), seed=spec.seed, clock=clock,
    )
    trial_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(trial_dir / "summary.json", summary.to_json())


def _names(specs: list[TrialSpec]) -> str:
    shown = ", ".join(s.name for s in specs[:5])
    return shown + (", ..." if len(specs) > 5 else "")


def say(text: str) -> None:
    """One ``dloctl sweep:`` line on stderr."""
    print(f"dloctl sweep: {text}", file=sys.stderr, flush=True)


def run_trials(sweep_dir: Path, specs: list[TrialSpec], args_for: ArgsFor, obj: str, quiet: bool, alone: bool = False) -> int:
    """Run ``specs`` (their directories already made room for) in rounds; returns 0, or 3 when a
    multirun failed without any trial dying (the launcher is broken: its log's tail is printed).
    ``alone``: the first round already counts as running each trial alone (a trial whose worker dies gets
    its ``error`` summary at once, not a rerun: a twin's trial cannot be rerun against the same twin)."""
    from dloctl.sweep.progress import ProgressBar, SweepWatcher

    watcher = SweepWatcher(sweep_dir, [s.name for s in specs])
    bar = None if quiet else ProgressBar(len(specs), already_done=watcher.poll().done)

    def poll() -> None:
        if bar is not None:
            bar.update(watcher.poll())

    queue: list[tuple[list[TrialSpec], bool]] = [(specs[i:i + CHUNK], alone) for i in range(0, len(specs), CHUNK)]
    try:
        while queue:
            batch, alone = queue.pop(0)
            code = run_multirun(sweep_dir, args_for(batch), poll, {PREFLIGHTED_ENV: "1"})  # specs: preflighted by the sweep
            left = [s for s in batch if trial_status(sweep_dir / s.name) is None]
            if code == 0 or not left:
                continue
            dead = [s for s in left if died(sweep_dir / s.name)]
            if not dead:
                say(f"the multirun exited with code {code}; last lines of {sweep_dir / 'sweep.log'}:")
                print("\n".join("  " + line for line in log_tail(sweep_dir)), file=sys.stderr)
                return 3
            if alone:
                for spec in dead:
                    reason = record_worker_died(sweep_dir / spec.name, obj, spec, code)
                    say(f"{spec.name}: {reason}; recorded as error, the battery goes on")
                continue
            rest = [s for s in left if s not in dead and not started(sweep_dir / s.name)]
            say(f"a worker died (the multirun exited with code {code}); {len(dead)} trials it left unfinished "
                 f"({_names(dead)}) run again one at a time to find which, {len(rest)} not started run after them")
            for spec in dead:
                make_room(sweep_dir / spec.name)
            queue[:0] = [([s], True) for s in dead] + ([(rest, False)] if rest else [])
    finally:
        if bar is not None:
            bar.update(watcher.poll())
            bar.close()
    return 0
