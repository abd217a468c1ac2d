"""Starting the multirun: launcher overrides, one sweep at a time per directory, the child process.

The multirun runs as a child process (``python -m dloctl.sweep``) whose output goes to ``sweep.log``,
so whatever the launcher prints never garbles the progress bar; the parent only watches files.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dloctl.errors import ConfigError

__all__ = ["hydra_quote", "launcher_overrides", "installed_launchers", "cores", "sweep_lock", "run_multirun"]

# the extras that install each launcher (pyproject's optional dependencies)
LAUNCHER_EXTRAS = {"ray": "ray", "submitit_slurm": "slurm", "submitit_local": "slurm"}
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


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextmanager
def sweep_lock(sweep_dir: Path) -> Iterator[None]:
    """Hold ``sweep_dir/.lock`` while a sweep runs there: a second ``dloctl sweep`` of the same
    directory would clear the first one's running trials. A lock left by a dead process on this host
    is taken over."""
    path = sweep_dir / ".lock"
    host = socket.gethostname()
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            owner = path.read_text(encoding="utf-8", errors="replace").strip()
            o_host, _, o_pid = owner.partition(" ")
            if o_host == host and o_pid.isdigit() and not _alive(int(o_pid)):
                path.unlink(missing_ok=True)
                continue
            raise ConfigError(f"{sweep_dir} is being run by another dloctl sweep (host and pid: {owner}); "
                              f"wait for it, or remove {path} if that process is gone") from None
    else:
        raise ConfigError(f"cannot take {path}")
    os.write(fd, f"{host} {os.getpid()}".encode())
    os.close(fd)
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run_multirun(sweep_dir: Path, hydra_args: list[str], names: list[str], quiet: bool) -> int:
    """Run the multirun child, drawing progress over the trials ``names`` until it exits; returns 0, or
    3 when it failed (its last log lines are printed)."""
    from dloctl.sweep.progress import ProgressBar, SweepWatcher

    log_path = sweep_dir / "sweep.log"
    env = dict(os.environ, HYDRA_FULL_ERROR="1")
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
    watcher = SweepWatcher(sweep_dir, names)
    bar = None if quiet else ProgressBar(len(names), already_done=watcher.poll().done)
    # SIGTERM (kill, a cancelled batch job) stops the multirun too, as Ctrl-C does: the child has its
    # own session and would otherwise outlive us
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        while child.poll() is None:
            if bar:
                bar.update(watcher.poll())
            time.sleep(0.5)
    except BaseException:
        os.killpg(child.pid, signal.SIGTERM)
        child.wait()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar:
            bar.update(watcher.poll())
            bar.close()
    if child.returncode != 0:
        tail = log_path.read_text(encoding="utf-8", errors="replace").splitlines()[-15:]
        print(f"dloctl sweep: the multirun exited with code {child.returncode}; last lines of {log_path}:",
              file=sys.stderr)
        print("\n".join("  " + line for line in tail), file=sys.stderr)
        return 3
    return 0
