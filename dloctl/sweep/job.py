"""The Hydra app a sweep launches: one trial per job, never an exception out of a job.

``python -m dloctl.sweep <hydra overrides>`` runs it with ``--multirun``. Whatever launcher Hydra is
given (joblib, submitit, ray) calls :func:`trial_job` in its workers; a job that raises would make
Hydra abort the remaining batch, so every exception is caught here and written to the trial's
``summary.json`` (status ``error``, with the traceback), and the battery goes on. A job whose process
dies outright (SIGKILL, the OOM killer) cannot write anything; ``dloctl sweep`` finds that trial from
outside (:mod:`dloctl.sweep.supervise`). The multirun and the joblib workers die with their parent
(:mod:`dloctl.lifeline`).

Test hooks, for the test suite only; unset (as always outside it) they do nothing:
``DLOCTL_TEST_SIGKILL_SEED=N``: the job of the trial with seed N SIGKILLs its own process as soon as that
trial's first trace line is written (a worker killed from outside, deterministically);
``DLOCTL_TEST_RAISE_SEED=N``: that job raises RuntimeError before the trial starts (a bug in a trial).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

from dloctl.config import register_schemas
from dloctl.lifeline import die_with_parent, pass_on_to_workers, stop_group_on_sigterm
from dloctl.sweep.launch import PREFLIGHTED_ENV

__all__ = ["trial_job", "main", "KILL_SEED_ENV", "RAISE_SEED_ENV", "PREFLIGHTED_ENV", "skip_batch_validation"]

KILL_SEED_ENV = "DLOCTL_TEST_SIGKILL_SEED"
RAISE_SEED_ENV = "DLOCTL_TEST_RAISE_SEED"

# Launcher workers compose each job's config before calling the task function; unpickling the task
# function imports this module first, so registering the schemas at import makes them available there.
register_schemas()


def trial_job(cfg: Any) -> int:
    """Hydra task function: run one trial in the job's output dir; returns the run's exit code."""
    from hydra.core.hydra_config import HydraConfig

    from dloctl.services import EXIT_INTERNAL, run_job
    from dloctl.sweep.plan import trial_status

    die_with_parent()  # a joblib worker: SIGTERM when the multirun dies
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        _test_hooks(cfg)
        code = run_job(cfg)
    except Exception as err:  # noqa: BLE001  # a crashed trial must not stop the battery
        if trial_status(run_dir) is None:
            _write_error(run_dir, cfg, err)
        print(traceback.format_exc(), file=sys.stderr)
        code = EXIT_INTERNAL
    return code


def _hooked(env: str, cfg: Any) -> bool:
    wanted = os.environ.get(env, "")
    return wanted.isdigit() and int(cfg.get("seed", -1)) == int(wanted)


def _test_hooks(cfg: Any) -> None:
    """The test hooks of the module docstring: raise now, or SIGKILL this process once the trial has
    written its first trace line."""
    from hydra.core.hydra_config import HydraConfig

    if _hooked(RAISE_SEED_ENV, cfg):
        raise RuntimeError(f"{RAISE_SEED_ENV} hook: this trial crashes")
    if not _hooked(KILL_SEED_ENV, cfg):
        return
    trace = Path(HydraConfig.get().runtime.output_dir) / "trace.jsonl"

    def kill_when_written() -> None:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            if trace.is_file() and trace.stat().st_size > 0:
                break
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=kill_when_written, daemon=True).start()


def _write_error(run_dir: Path, cfg: Any, err: Exception) -> None:
    from omegaconf import OmegaConf

    from dloctl.loop.records import TrialSummary
    from dloctl.loop.sinks import RunWriter

    def get(key: str, default: Any) -> Any:
        try:
            return OmegaConf.select(cfg, key, default=default)
        except Exception:  # noqa: BLE001  # the config itself may be what is broken
            return default

    nan = math.nan
    summary = TrialSummary(
        status="error", reason=f"{type(err).__name__}: {err}", iterations=0, final_mean_error_mm=nan,
        final_max_error_mm=nan, initial_mean_error_mm=nan, time_to_1mm_s=None, duration_s=0.0, wall_s=0.0,
        object=str(get("object.name", "")), task=str(get("task.name", "")), seed=int(get("seed", 0)),
        traceback=traceback.format_exc(),
    )
    RunWriter(run_dir).on_end(summary)


def skip_batch_validation() -> None:
    """Let Hydra's basic sweeper launch a batch without composing every job's config first.

    Before launching a batch, ``BasicSweeper.sweep`` composes each job's config once to validate it
    (``validate_batch_is_legal``: ~0.25 s a trial, ~9 s before the first of a 35-trial battery starts),
    and each launcher worker composes it again to run it. A sweep's trial configs are dloctl's own
    (``battery_conf/trial/*.yaml``, written by ``plan.write_trial_configs``), and ``dloctl sweep``
    checked each trial's values on the composed base config before starting the multirun
    (``preflight.check_trial``: a trial whose values fail gets an error summary and is not launched), so
    the first composition is skipped when the caller says so (``launch.PREFLIGHTED_ENV``). What the
    preflight does not exercise — Hydra composing ``+trial=<name>`` from the search path in the worker —
    then fails in that job's worker instead of before the first trial: the multirun exits non-zero, the
    trials it cut short are run again, and ``dloctl sweep`` prints the tail of ``sweep.log`` (Hydra's
    error) and exits 3 (supervise.run_trials).
    Raises AttributeError if this Hydra's sweeper has no such step (tests/test_sweep_battery.py checks
    that it has)."""
    # on the sweepers' base class: Hydra's plugin scan re-executes the core plugins' modules (a new
    # BasicSweeper class), while the interface module stays the one imported here (hydra-core 1.3, pinned < 1.4)
    from hydra.plugins.sweeper import Sweeper

    if not callable(getattr(Sweeper, "validate_batch_is_legal", None)):
        raise AttributeError("hydra's Sweeper has no validate_batch_is_legal")

    def preflighted(self: Any, batch: Any) -> None:
        return None

    Sweeper.validate_batch_is_legal = preflighted  # type: ignore[method-assign]


def main(argv: list[str]) -> int:
    """Run the multirun with ``argv`` as Hydra overrides."""
    import hydra

    from dloctl.services import CONF_PACKAGE

    if os.environ.get(PREFLIGHTED_ENV) == "1":
        skip_batch_validation()
    die_with_parent()  # SIGTERM when dloctl sweep dies (even by SIGKILL)
    stop_group_on_sigterm()  # ... and on SIGTERM, the launcher's workers too
    pass_on_to_workers(local_children=any(a == "hydra/launcher=joblib" for a in argv))
    app = hydra.main(config_path=f"pkg://{CONF_PACKAGE}", config_name="config", version_base="1.3")(trial_job)
    saved = sys.argv
    sys.argv = ["dloctl-sweep-job", "--multirun", *argv]
    try:
        app()
    finally:
        sys.argv = saved
    return 0
