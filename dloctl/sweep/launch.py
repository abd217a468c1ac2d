"""Starting the multirun: launcher overrides, one sweep at a time per directory, the child process.

The multirun runs as a child process (``python -m dloctl.sweep``) whose output goes to ``sweep.log``,
so whatever the launcher prints never garbles the progress bar; the parent only watches files. The
child and the launcher's workers die with the parent (:mod:`dloctl.lifeline`).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from dloctl.errors import ConfigError
from dloctl.lifeline import PARENT_ENV, stop_process
from dloctl.signals import sigterm_as_interrupt

# set (to "1") in a multirun's environment by a caller that checked every trial's config before starting
# it (dloctl sweep's preflight): the multirun then skips Hydra's composing them all first (job.skip_batch_validation)
PREFLIGHTED_ENV = "DLOCTL_SWEEP_PREFLIGHTED"

__all__ = ["hydra_quote", "launcher_overrides", "installed_launchers", "cores", "sweep_lock", "run_multirun", "log_tail",
           "POLL_S"]

# the extras that install each launcher (pyproject's optional dependencies)
LAUNCHER_EXTRAS = {"ray": "ray", "submitit_slurm": "slurm", "submitit_local": "slurm"}
POLL_S = 0.5  # how often the parent looks at the sweep directory while the multirun runs [s]
STOP_WAIT_S = 15.0  # on a stop, how long the multirun gets (it takes GROUP_GRACE_S = 5 s at most) before SIGKILL [s]
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def hydra_quote(text: str) -> str:
    """A Hydra override value quoted (paths may hold spaces or characters of the override grammar)."""
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def installed_launchers() -> list[str]:
    from hydra.core.config_store import ConfigStore
    from hydra.core.plugins import Plugins

    Plugins.instance()  # discovering the plugins stores their launcher configs
    return sorted(n.removesuffix(".yaml") for n in ConfigStore.instance().list("hydra/launcher"))


def launcher_overrides(launcher: list[str], jobs: int | None, pending: int) -> tuple[list[str], str]:
    """(the launcher overrides to pass, the launcher's name) for the user's ``hydra*`` overrides and
    ``--jobs``. Default: joblib with one worker per core. Refuses a launcher that is not installed."""
    chosen = [o for o in launcher if o.startswith("hydra/launcher=")]
    name = chosen[-1].partition("=")[2] if chosen else "joblib"
    installed = installed_launchers()
    if name not in installed:
        extra = LAUNCHER_EXTRAS.get(name)
        hint = f" (pip install 'dloctl[{extra}]')" if extra else ""
        raise ConfigError(f"hydra/launcher {name!r} is not installed{hint}; installed: {', '.join(installed)}")
    out = list(launcher) if chosen else ["hydra/launcher=joblib", *launcher]
    if name == "joblib" and not any(o.startswith("hydra.launcher.n_jobs=") for o in launcher):
        out.append(f"hydra.launcher.n_jobs={max(1, min(jobs or cores(), pending))}")
    elif name.startswith("submitit") and jobs:
        out.append(f"hydra.launcher.array_parallelism={jobs}")
    elif jobs and name != "joblib":
        raise ConfigError(f"--jobs is not mapped for hydra/launcher={name}; set its own hydra.launcher.* key")
    return out, name


LOCK_WAIT_S = 20.0  # a dead sweep's processes end within GROUP_GRACE_S + ORPHAN_GRACE_S (lifeline): wait that long


@contextmanager
def sweep_lock(sweep_dir: Path) -> Iterator[None]:
    """Own ``sweep_dir`` while a sweep runs there (``dloctl.loop.rundir.RunDirLock`` on the sweep
    directory: ``.lock`` names this process): a second ``dloctl sweep`` of the same directory would
    clear the first one's running trials. A lock whose owner died is taken over once the processes it
    started have ended (they die with it, see :mod:`dloctl.lifeline`; they are waited for up to
    LOCK_WAIT_S); until then, and while the owner lives, one-line ConfigError."""
    from dloctl.loop.rundir import RunDirBusy, RunDirLock, owner

    lock = RunDirLock(sweep_dir)
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            lock.acquire()
            break
        except RunDirBusy as err:
            info = owner(sweep_dir)
            if info is not None and not info.is_alive() and time.monotonic() < deadline:
                time.sleep(0.2)  # its workers are still stopping
                continue
            if info is not None and info.is_alive():
                since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.started))
                raise ConfigError(f"{sweep_dir} is being run by another dloctl sweep (pid {info.pid} on {info.hostname}, "
                                  f"since {since}); wait for it to end or stop it") from None
            raise ConfigError(f"{sweep_dir} is being run by another dloctl sweep: {err}") from None
    try:
        yield
    finally:
        lock.release()


def _stop(child: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the multirun's group (it stops its workers within GROUP_GRACE_S, then SIGKILLs them);
    if it is not gone within STOP_WAIT_S (a process that cannot run its handler: a loaded machine, a
    native call), SIGKILL the group: a stop is bounded whatever state the multirun is in. Workers outside
    the group still die with it (lifeline)."""
    stop_process(child, signal.SIGTERM, STOP_WAIT_S, group=True)


def run_multirun(sweep_dir: Path, hydra_args: list[str], on_poll: Callable[[], None] | None = None,
                 extra_env: dict[str, str] | None = None) -> int:
    """Run the multirun child until it exits, calling ``on_poll`` every POLL_S; returns its exit code
    (negative: killed by that signal). SIGINT and SIGTERM stop it (and its workers) and re-raise as
    KeyboardInterrupt. The child dies with this process even if this one is SIGKILLed (lifeline)."""
    log_path = sweep_dir / "sweep.log"
    env = dict(os.environ, HYDRA_FULL_ERROR="1", **(extra_env or {}))
    env[PARENT_ENV] = str(os.getpid())
    # one worker per core, each single-threaded (joblib's loky workers get this anyway, the 1-worker
    # and submitit paths would not): no oversubscription, and the same BLAS path whatever the launcher
    for var in THREAD_VARS:
        env.setdefault(var, "1")
    with open(log_path, "a", encoding="utf-8") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} python -m dloctl.sweep {' '.join(hydra_args)}\n")
        log.flush()
        # own session: on Ctrl-C the whole multirun (launcher workers included) is stopped as a group
        child = subprocess.Popen([sys.executable, "-m", "dloctl.sweep", *hydra_args], stdout=log,
                                 stderr=subprocess.STDOUT, env=env, start_new_session=True)
    # SIGTERM (kill, a cancelled batch job) stops the multirun too, as Ctrl-C does
    try:
        with sigterm_as_interrupt():
            try:
                while child.poll() is None:
                    if on_poll:
                        on_poll()
                    time.sleep(POLL_S)
            except BaseException:
                _stop(child)
                raise
    finally:
        if on_poll:
            on_poll()
    return child.returncode


def log_tail(sweep_dir: Path, lines: int = 15) -> list[str]:
    """The last ``lines`` lines of ``sweep.log``."""
    try:
        return (sweep_dir / "sweep.log").read_text(encoding="utf-8", errors="replace").splitlines()[-lines:]
    except OSError:
        return []
