"""A sweep's processes die with the process that started them.

``dloctl sweep`` (the parent) starts the multirun (``python -m dloctl.sweep``, the child) in a session of
its own, and the joblib launcher starts its workers from the child. Without help a SIGKILLed parent
leaves the child and its workers running with ppid 1, still writing trials that an immediate re-run then
starts again. So:

- The parent gives the child ``DLOCTL_SWEEP_PARENT=<its pid>``. The child, first thing, asks the kernel
  for SIGTERM when its parent dies (Linux ``prctl(PR_SET_PDEATHSIG, SIGTERM)``, through ctypes), then
  compares ``getppid()`` with that pid: a parent that died before the request was made is noticed too.
- The child leads its own process group (its session), and its SIGTERM handler sends SIGTERM to that
  whole group, the launcher's workers included, waits up to GROUP_GRACE_S for them to end, then
  SIGKILLs what is left of the group and itself.
- The child passes ``DLOCTL_SWEEP_PARENT=<its pid>`` on to its workers when the launcher is joblib
  (workers are its own children); each worker makes the same request at the start of every job and
  runs a watchdog thread that SIGKILLs the worker ORPHAN_GRACE_S after it finds itself re-parented, so a
  SIGKILLed child does not leave its workers running either. Other launchers' jobs (submitit, ray) are
  managed by their schedulers and are left alone.

A job that receives SIGTERM ends its trial as ``interrupted`` (``dloctl.cli.run_job``). Elsewhere than on
Linux there is no parent-death signal: only the group handling and the resume's lock checks protect.

``stop_process`` is the bounded stop of a child (a signal, a wait, then SIGKILL) that the sweep's driver
uses for its multirun's group and the twin battery for a twin. Signal *handlers* are
``dloctl.signals``' (this module installs its SIGTERM handler through it).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from dloctl.signals import ignore, install

__all__ = ["PARENT_ENV", "set_parent_death_signal", "die_with_parent", "stop_group_on_sigterm", "pass_on_to_workers",
           "stop_process"]

PARENT_ENV = "DLOCTL_SWEEP_PARENT"
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
GROUP_GRACE_S = 5.0  # the multirun waits this long for its workers to end their trials before SIGKILL
WATCH_PERIOD_S = 0.5  # how often a worker looks whether it has been re-parented
ORPHAN_GRACE_S = 8.0  # a re-parented process SIGKILLs itself this long after it noticed (> GROUP_GRACE_S)


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies; False where unsupported.

    (Linux sends it when the *thread* that started this process ends; the processes concerned here are
    started from their parent's main thread.)"""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _parent_pid() -> int | None:
    """The pid in ``DLOCTL_SWEEP_PARENT`` when it names another process (None: unset, or this one)."""
    value = os.environ.get(PARENT_ENV, "")
    return int(value) if value.isdigit() and int(value) != os.getpid() else None


def die_with_parent() -> None:
    """If ``DLOCTL_SWEEP_PARENT`` names another process: SIGTERM to this one when it dies, SIGTERM now if
    it has died already (this process was re-parented), and (once per process) a watchdog thread that
    SIGKILLs this process ORPHAN_GRACE_S after it finds it re-parented: a trial that swallowed the
    SIGTERM must not go on writing. Nothing when the variable is unset or names this process."""
    global _watchdog
    parent = _parent_pid()
    if parent is None:
        return
    set_parent_death_signal(signal.SIGTERM)
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)
    if _watchdog is None:
        _watchdog = threading.Thread(target=_watch, args=(parent,), name="dloctl-orphan-watchdog", daemon=True)
        _watchdog.start()


_watchdog: threading.Thread | None = None


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(WATCH_PERIOD_S)
    time.sleep(ORPHAN_GRACE_S)  # the SIGTERM's own handling (an interrupted summary) goes first
    os.kill(os.getpid(), signal.SIGKILL)


def _others_in_group(pgrp: int) -> list[int]:
    """Live members of process group ``pgrp`` other than this process that do not ignore SIGTERM (loky's
    resource tracker ignores it and ends when its clients have). Empty without /proc."""
    me, out = os.getpid(), []
    try:
        entries = [e for e in os.listdir("/proc") if e.isdigit()]
    except OSError:
        return []
    for entry in entries:
        pid = int(entry)
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            fields = stat[stat.rfind(")") + 2:].split()
            if pid == me or int(fields[2]) != pgrp or fields[0] in ("Z", "X"):
                continue
            ignored = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("SigIgn:"))
        except (OSError, ValueError, IndexError, StopIteration):
            continue
        if not int(ignored.split()[1], 16) >> (signal.SIGTERM - 1) & 1:
            out.append(pid)
    return out


def _stop_group(signum: int, frame: FrameType | None) -> None:
    """SIGTERM to the group (the workers end their trials as interrupted), wait for them up to
    GROUP_GRACE_S, then SIGKILL whatever is left of the group, this process last."""
    ignore(signal.SIGTERM)  # the group's signal reaches this process too
    pgrp = os.getpgrp()
    with contextlib.suppress(OSError):
        os.killpg(pgrp, signal.SIGTERM)
    deadline = time.monotonic() + GROUP_GRACE_S
    while time.monotonic() < deadline and _others_in_group(pgrp):
        time.sleep(0.1)
    with contextlib.suppress(OSError):
        os.killpg(pgrp, signal.SIGKILL)
    os._exit(128 + signal.SIGTERM)


def stop_group_on_sigterm() -> bool:
    """In a process that leads its process group: on SIGTERM, stop the whole group (see
    :func:`_stop_group`). Returns whether the handler was installed (not when this process does not
    lead its group: that group is a shell's job, whose other members are not ours)."""
    if os.getpgrp() != os.getpid():
        return False
    install(signal.SIGTERM, _stop_group)
    return True


def pass_on_to_workers(local_children: bool) -> None:
    """Make this process the one the launcher's workers must die with (``local_children``: they are
    this process's own children, as joblib's are), or make sure they are not told to (other launchers)."""
    if local_children:
        os.environ[PARENT_ENV] = str(os.getpid())
    else:
        os.environ.pop(PARENT_ENV, None)


def stop_process(proc: subprocess.Popen[Any], sig: int, wait_s: float, group: bool = False,
                 kill_wait_s: float | None = None) -> int:
    """Stop a child within a bound: ``sig`` to it (``group``: to its whole process group, which it leads,
    even if the child itself has ended: its group's other members may not have), wait up to ``wait_s``
    [s] for it to end, then SIGKILL (the group) and wait up to ``kill_wait_s`` [s] (None: as long as it
    takes). A child (group) that is already gone is not an error. Returns its exit code (negative: ended
    by that signal); raises ``subprocess.TimeoutExpired`` only if it outlives the SIGKILL's wait."""
    if not group and proc.poll() is not None:
        return int(proc.returncode)
    _send(proc, sig, group)
    try:
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        _send(proc, signal.SIGKILL, group)
        proc.wait(timeout=kill_wait_s)
    return int(proc.returncode)


def _send(proc: subprocess.Popen[Any], sig: int, group: bool) -> None:
    with contextlib.suppress(ProcessLookupError):
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
