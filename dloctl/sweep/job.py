"""The Hydra app a sweep launches: one trial per job, never an exception out of a job.

``python -m dloctl.sweep <hydra overrides>`` runs it with ``--multirun``. Whatever launcher Hydra is
given (joblib, submitit, ray) calls :func:`trial_job` in its workers; a job that raises would make
Hydra abort the remaining batch, so every exception is caught here and written to the trial's
``summary.json`` (status ``error``, with the traceback), and the battery goes on.
"""

from __future__ import annotations

import math
import sys
import traceback
from pathlib import Path
from typing import Any

from dloctl.config import register_schemas

__all__ = ["trial_job", "main"]

# Launcher workers compose each job's config before calling the task function; unpickling the task
# function imports this module first, so registering the schemas at import makes them available there.
register_schemas()


def trial_job(cfg: Any) -> int:
    """Hydra task function: run one trial in the job's output dir; returns the run's exit code."""
    from hydra.core.hydra_config import HydraConfig

    from dloctl.cli import EXIT_INTERNAL, run_job
    from dloctl.sweep.plan import trial_status

    try:
        return run_job(cfg)
    except Exception as err:  # noqa: BLE001  # a crashed trial must not stop the battery
        run_dir = Path(HydraConfig.get().runtime.output_dir)
        if trial_status(run_dir) is None:
            _write_error(run_dir, cfg, err)
        print(traceback.format_exc(), file=sys.stderr)
        return EXIT_INTERNAL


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


def main(argv: list[str]) -> int:
    """Run the multirun with ``argv`` as Hydra overrides."""
    import hydra

    from dloctl.cli import CONF_PACKAGE

    app = hydra.main(config_path=f"pkg://{CONF_PACKAGE}", config_name="config", version_base="1.3")(trial_job)
    saved = sys.argv
    sys.argv = ["dloctl-sweep-job", "--multirun", *argv]
    try:
        app()
    finally:
        sys.argv = saved
    return 0
