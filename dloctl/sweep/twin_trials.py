"""Hardware-in-the-loop batteries (``twin: true``): each trial against its own digital twin of the cell.

For every trial, one at a time: ``dloctl twin object=OBJ task=TASK seed=SEED [twin_args]`` starts (its
files in ``<sweep>/twins/<trial>/``: ``twin.json`` with the twin's hidden truth, ``target.json``), the
trial runs as a multirun of one with the battery's overrides followed by the twin's ``dloctl run``
overrides (``robot=franka``, ``perception=optitrack``, the arms' addresses and base poses, Motive's
address, ``task.target=file`` with the twin's attainable target for that seed, ``clock=realtime``), and
the twin is stopped. The twin uses the machine's cores (franky-sim's 1 kHz loops): trials never run in
parallel. A twin that does not start gives its trial an ``error`` summary naming why, and the battery
goes on; a sweep that is stopped (Ctrl-C, SIGTERM) stops the twin too.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

from dloctl.errors import ConfigError, HardwareError
from dloctl.sweep.plan import TrialSpec, trial_status
from dloctl.sweep.supervise import record_error, run_trials

__all__ = ["run_twin_trials", "TWINS_SUBDIR", "require_twin"]

TWINS_SUBDIR = "twins"
ArgsWith = Callable[[list[TrialSpec], list[str]], list[str]]  # (trials, extra run overrides) -> multirun args


def require_twin() -> None:
    """One line (ConfigError) when the twin cannot run here: it needs franky and franky-sim."""
    missing = [m for m in ("franky", "franky_sim") if importlib.util.find_spec(m) is None]
    if missing:
        raise ConfigError(f"a twin battery needs {' and '.join(missing)}: pip install franky-control==2.0.0 franky-sim==1.0.4 "
                          "(both are in the dev extra; docs/twin.md)")


def _say(text: str) -> None:
    print(f"dloctl sweep: {text}", file=sys.stderr, flush=True)


def run_twin_trials(sweep_dir: Path, specs: list[TrialSpec], obj: str, task: str, twin_args: list[str],
                    args_with: ArgsWith, quiet: bool) -> int:
    """Run ``specs`` one after the other, each against a fresh twin; returns the largest exit code of
    their multiruns (0 when all ran to an end)."""
    from dloctl.sweep.validate import read_summary
    from dloctl.twin.process import start_twin

    require_twin()
    code = 0
    for i, spec in enumerate(specs, 1):
        twin_dir = sweep_dir / TWINS_SUBDIR / spec.name
        if twin_dir.exists():
            shutil.rmtree(twin_dir)  # the twin of an earlier run of this trial: its target is written again
        args = [f"object={obj}", f"task={task}", f"seed={spec.seed}", *twin_args]
        _say(f"{spec.name} ({i}/{len(specs)}): starting dloctl twin {' '.join(args)}")
        try:
            twin = start_twin(args, twin_dir)
        except HardwareError as err:
            reason = f"twin: {err}"
            record_error(sweep_dir / spec.name, obj, spec, reason, task)
            _say(f"{spec.name}: error: {reason}")
            continue
        try:
            extra = [str(o) for o in twin.info["overrides"]]

            def args_for(batch: list[TrialSpec], extra: list[str] = extra) -> list[str]:
                return args_with(batch, extra)

            code = max(code, run_trials(sweep_dir, [spec], args_for, obj, quiet))
        finally:
            twin.stop()
        summary, _, _ = read_summary(sweep_dir / spec.name / "summary.json")
        if summary is not None and trial_status(sweep_dir / spec.name) is not None:
            _say(f"{spec.name}: {summary.get('status')}, final mean error {float(summary.get('final_mean_error_mm') or 'nan'):.3f} mm")
    return code
