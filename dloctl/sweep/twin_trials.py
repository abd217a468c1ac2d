"""Hardware-in-the-loop batteries (``twin: true``): each trial against its own digital twin of the cell.

For every trial, one at a time: ``dloctl twin object=OBJ task=TASK seed=SEED [twin_args]`` starts (its
files in ``<sweep>/twins/<trial>/``: ``twin.json`` with the twin's hidden truth, ``target.json``), the
trial runs as a multirun of one with the battery's overrides followed by the twin's ``dloctl run``
overrides (``robot=franka``, ``perception=optitrack``, the arms' addresses and base poses, Motive's
address, ``task.target=file`` with the twin's attainable target for that seed, ``clock=realtime``), and
the twin is stopped (its output in ``twin.log`` beside its files). The twin uses the machine's cores
(franky-sim's 1 kHz loops): trials never run in parallel, and only on this machine (the twin listens on
loopback: the joblib and basic launchers only). ``--nominal`` in ``twin_args``: the trials get the twin's
nominal base poses (as a user knows them before ``dloctl calibrate``) instead of its true ones. A twin that
does not start gives its trial an ``error`` summary naming why (``--retry-errors`` runs it again), and
the battery goes on; a trial whose worker dies is not rerun against the same twin; a sweep that is
stopped (Ctrl-C, SIGTERM, even while a twin starts) stops the twin, and a twin whose sweep dies anyway
(SIGKILL) dies with it.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import shutil
from collections.abc import Callable
from pathlib import Path

from dloctl.errors import ConfigError, HardwareError
from dloctl.signals import sigterm_as_interrupt
from dloctl.sweep.plan import TrialSpec, trial_status
from dloctl.sweep.supervise import record_error, run_trials, say

__all__ = ["run_twin_trials", "TWINS_SUBDIR", "require_twin"]

TWINS_SUBDIR = "twins"
ArgsWith = Callable[[list[TrialSpec], list[str]], list[str]]  # (trials, extra run overrides) -> multirun args


def require_twin() -> None:
    """One line (ConfigError) when the twin cannot run here: it needs franky and franky-sim."""
    missing = [m for m in ("franky", "franky_sim") if importlib.util.find_spec(m) is None]
    if missing:
        raise ConfigError(f"a twin battery needs {' and '.join(missing)}: pip install franky-control==2.0.0 franky-sim==1.0.4 "
                          "(both are in the dev extra; docs/twin.md)")


def run_twin_trials(sweep_dir: Path, specs: list[TrialSpec], obj: str, task: str, twin_args: list[str],
                    args_with: ArgsWith, quiet: bool) -> int:
    """Run ``specs`` one after the other, each against a fresh twin; returns the largest exit code of
    their multiruns (0 when all ran to an end). SIGTERM is Ctrl-C for the whole of it (while a twin starts
    or stops too): the twin is stopped, and a twin whose parent dies anyway dies with it (lifeline)."""
    require_twin()
    with sigterm_as_interrupt():
        code = 0
        for i, spec in enumerate(specs, 1):
            code = max(code, _one_trial(sweep_dir, spec, i, len(specs), obj, task, twin_args, args_with, quiet))
        return code


def _one_trial(sweep_dir: Path, spec: TrialSpec, i: int, n: int, obj: str, task: str, twin_args: list[str],
               args_with: ArgsWith, quiet: bool) -> int:
    from dloctl.sweep.validate import read_summary
    from dloctl.twin.process import start_twin

    twin_dir = sweep_dir / TWINS_SUBDIR / spec.name
    if twin_dir.exists():
        shutil.rmtree(twin_dir)  # the twin of an earlier run of this trial: its target is written again
    args = [f"object={obj}", f"task={task}", f"seed={spec.seed}", *twin_args]
    say(f"{spec.name} ({i}/{n}): starting dloctl twin {' '.join(args)}")
    try:
        twin = start_twin(args, twin_dir)
    except HardwareError as err:
        reason = f"twin: {err}"
        record_error(sweep_dir / spec.name, obj, spec, reason, task, clock="realtime")
        say(f"{spec.name}: error: {reason} (dloctl sweep ... --retry-errors runs it again)")
        return 0
    code = 0
    try:
        # the base poses the twin's user knows: its true ones, or with --nominal the uncalibrated ones
        key = "overrides_nominal" if "--nominal" in twin_args else "overrides"
        extra = [str(o) for o in twin.info[key]]

        def args_for(batch: list[TrialSpec], extra: list[str] = extra) -> list[str]:
            return args_with(batch, extra)

        # alone: a trial whose worker dies is not run again against this twin (its arms moved, its faults fired)
        code = run_trials(sweep_dir, [spec], args_for, obj, quiet, alone=True)
    finally:
        twin.stop()
        with contextlib.suppress(OSError):
            (twin_dir / "twin.log").write_text("\n".join(twin.lines) + "\n", encoding="utf-8")
    summary, _, _ = read_summary(sweep_dir / spec.name / "summary.json")
    if summary is not None and trial_status(sweep_dir / spec.name) is not None:
        final = summary.final_mean_error_mm  # a typed summary: a null on disk reads as NaN
        shown = "none" if math.isnan(final) else f"{final:.3f} mm"
        say(f"{spec.name}: {summary.status}, final mean error {shown}")
    return code
