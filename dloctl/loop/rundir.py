"""A run directory's safety: atomic writes, one owning process, writability checked up front, signals.

- ``atomic_write_text`` / ``atomic_write_json``: write a temp file in the same directory, flush, fsync,
  ``os.replace`` — a reader sees the old file or the new one, never half of one. An OS error becomes
  ``RunWriteError`` (one line: the file and the OS error) and the temp file is removed.
- ``RunDirLock``: ``run_dir/.lock`` names the owning process (JSON: pid, its start time in clock ticks
  since boot from ``/proc/<pid>/stat`` field 22 so a reused pid is not mistaken for the owner, the boot id,
  its process group, hostname, wall time of acquisition). A live owner → ``RunDirBusy``. A dead owner
  (pid gone, a zombie, or the pid now belongs to a process with another start time) is taken over only
  once none of its descendants is alive; see ``live_descendants`` for how they are found.
- ``check_writable``: before anything is built, the run directory can be created and written, and no
  component of its path is longer than the filesystem allows; otherwise one-line ``ConfigError``.

Signal handling (``signals_as_interrupt`` and its companions) is :mod:`dloctl.signals`'.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
import socket
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from dloctl.errors import ConfigError, DloctlError

__all__ = [
    "LOCK_NAME",
    "OWNER_ENV",
    "RunWriteError",
    "RunDirBusy",
    "LockInfo",
    "RunDirLock",
    "owner",
    "check_free",
    "live_descendants",
    "process_start_ticks",
    "atomic_write_text",
    "atomic_write_json",
    "check_writable",
    "check_creatable",
]

LOCK_NAME = ".lock"
# Set in the owner's environment while it holds a lock ("<pid>:<start ticks>"): every process it starts
# inherits it, so descendants are found even after the owner died and they were re-parented to init.
OWNER_ENV = "DLOCTL_RUN_OWNER"


class RunWriteError(DloctlError, OSError):
    """A write into the run directory failed (disk full, read-only, ...); the message names the file."""


class RunDirBusy(ConfigError):
    """The run directory is owned by another live process (or by live descendants of a dead one)."""


# ---------------------------------------------------------------------------------------------- /proc


def _proc_stat(pid: int) -> list[str] | None:
    """Fields 3.. of ``/proc/<pid>/stat`` (state, ppid, pgrp, ...), or None if there is no such process.

    The command name (field 2) is in parentheses and may itself hold spaces or parentheses, so the
    fields are split after the *last* ``)``.
    """
    try:
        raw = Path(f"/proc/{pid}/stat").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    return raw[raw.rfind(")") + 2 :].split()


def _have_proc() -> bool:
    return Path("/proc/self/stat").exists()


def process_start_ticks(pid: int) -> int | None:
    """Start time of ``pid`` in clock ticks after boot (``/proc/<pid>/stat`` field 22), None if unknown."""
    fields = _proc_stat(pid)
    if fields is None or len(fields) < 20:
        return None
    return int(fields[19])


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text(encoding="utf-8").strip()
    except OSError:
        return ""


def _pid_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _alive(pid: int, start_ticks: int | None) -> bool:
    """True if ``pid`` is a running (non-zombie) process started at ``start_ticks`` (when given)."""
    if pid <= 0:
        return False
    if not _have_proc():
        return _pid_exists(pid)
    fields = _proc_stat(pid)
    if fields is None or fields[0] in ("Z", "X"):
        return False
    return start_ticks is None or int(fields[19]) == start_ticks


# ---------------------------------------------------------------------------------------------- lock


@dataclass(frozen=True)
class LockInfo:
    """Contents of ``run_dir/.lock``: who owns the directory.

    Attributes:
        pid: the owner's process id.
        start_ticks: its start time, clock ticks after boot (None where /proc is missing).
        boot_id: the kernel's boot id when the lock was taken ("" if unknown): after a reboot every old
            owner is dead whatever its pid.
        pgid: the owner's process group; a group the owner leads (pgid == pid) is searched for survivors.
        hostname: where the owner runs; a lock from another host cannot be checked and counts as live.
        started: wall-clock time of acquisition, seconds since the epoch.
    """

    pid: int
    start_ticks: int | None
    boot_id: str
    pgid: int
    hostname: str
    started: float

    @classmethod
    def mine(cls) -> LockInfo:
        pid = os.getpid()
        return cls(pid, process_start_ticks(pid), _boot_id(), os.getpgid(0), socket.gethostname(), time.time())

    @property
    def token(self) -> str:
        """The value of ``OWNER_ENV`` in the owner's descendants."""
        return f"{self.pid}:{self.start_ticks}"

    def same_owner(self, other: LockInfo) -> bool:
        return (self.pid, self.start_ticks, self.boot_id, self.hostname) == (other.pid, other.start_ticks, other.boot_id, other.hostname)

    def is_local(self) -> bool:
        return self.hostname == socket.gethostname()

    def is_alive(self) -> bool:
        """True if the owner process is running (a lock from another host is assumed live)."""
        if not self.is_local():
            return True
        if self.boot_id and _boot_id() and self.boot_id != _boot_id():
            return False
        return _alive(self.pid, self.start_ticks)


def live_descendants(info: LockInfo) -> list[int]:
    """Pids of live processes that may still write for the (dead) owner ``info``, excluding this process.

    Found by scanning ``/proc`` for processes (not zombies) that
    - have the owner as parent (only while they are not yet re-parented; checked against a reused pid by
      requiring they started after the owner), or
    - are in the owner's process group, when the owner led that group (``dloctl`` started from a shell
      leads its job's group; a group it merely joined belongs to the shell or test runner and says nothing), or
    - carry ``OWNER_ENV=<pid>:<start ticks>`` of that owner in their environment (inherited by everything
      it started, re-parented or not, in any group; unreadable for other users' processes).
    Returns [] without /proc (nothing can be checked) or after a reboot.
    """
    if not _have_proc() or (info.boot_id and _boot_id() and info.boot_id != _boot_id()):
        return []
    me = os.getpid()
    needle = f"{OWNER_ENV}={info.token}".encode()
    found = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit() or int(entry.name) in (me, info.pid):
            continue
        pid = int(entry.name)
        fields = _proc_stat(pid)
        if fields is None or fields[0] in ("Z", "X") or len(fields) < 20:
            continue
        ppid, pgrp, start = int(fields[1]), int(fields[2]), int(fields[19])
        after = info.start_ticks is None or start >= info.start_ticks
        if (ppid == info.pid and after) or (info.pgid == info.pid and pgrp == info.pgid):
            found.append(pid)
            continue
        try:
            environ = Path(f"/proc/{pid}/environ").read_bytes()
        except OSError:
            continue
        if needle in environ.split(b"\0"):
            found.append(pid)
    return sorted(found)


def _read_lock(path: Path) -> LockInfo | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return LockInfo(
            pid=int(data["pid"]),
            start_ticks=None if data.get("start_ticks") is None else int(data["start_ticks"]),
            boot_id=str(data.get("boot_id", "")),
            pgid=int(data.get("pgid", -1)),
            hostname=str(data.get("hostname", "")),
            started=float(data.get("started", 0.0)),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None


def owner(run_dir: str | os.PathLike[str]) -> LockInfo | None:
    """The parsed ``run_dir/.lock``, or None if there is none (or it is unreadable, which counts as stale).

    The owner may be dead: check ``info.is_alive()`` and ``live_descendants(info)``, or call ``check_free``.
    """
    return _read_lock(Path(run_dir) / LOCK_NAME)


def _busy_message(run_dir: Path, info: LockInfo) -> str | None:
    """Why ``run_dir`` may not be taken from ``info``'s owner, or None if it may."""
    if info.same_owner(LockInfo.mine()):
        return f"run dir {run_dir} is already in use by this process (pid {info.pid})"
    if not info.is_local():
        return f"run dir {run_dir} is in use by pid {info.pid} on host {info.hostname} (remove {run_dir / LOCK_NAME} if that run is over)"
    if info.is_alive():
        return f"run dir {run_dir} is in use by pid {info.pid} (another dloctl run or sweep writes there; choose another hydra.run.dir)"
    left = live_descendants(info)
    if left:
        shown = ", ".join(map(str, left[:5])) + (", ..." if len(left) > 5 else "")
        return f"run dir {run_dir}: its owner pid {info.pid} has died but its processes {shown} are still running; stop them first"
    return None


def check_free(run_dir: str | os.PathLike[str]) -> None:
    """Raise ``RunDirBusy`` if ``RunDirLock(run_dir).acquire()`` would refuse now (no lock is taken)."""
    info = owner(run_dir)
    if info is not None:
        msg = _busy_message(Path(run_dir), info)
        if msg:
            raise RunDirBusy(msg)


@contextlib.contextmanager
def _dir_guard(run_dir: Path) -> Iterator[None]:
    """Serialise acquire/release among processes with ``flock`` on the directory itself.

    Without it two processes that both find a stale lock could each remove the other's fresh one.
    The kernel drops the flock when its holder dies, so the guard itself can never go stale. Where
    flock on a directory is not supported (some network filesystems) the guard is skipped.
    """
    try:
        import fcntl

        fd = os.open(run_dir, os.O_RDONLY)
    except (ImportError, OSError):
        yield
        return
    try:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the flock


class RunDirLock:
    """Exclusive ownership of a run directory by this process (``with RunDirLock(d): ...``).

    ``acquire()`` raises ``RunDirBusy`` (a ``ConfigError``: one line naming the directory and pid) when a
    live process, or a live descendant of a dead owner, holds it; ``release()`` removes the lock if it is
    still ours and is idempotent. While held, ``OWNER_ENV`` is set in ``os.environ`` so child processes
    can be traced to this owner.
    """

    def __init__(self, run_dir: str | os.PathLike[str]) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.info: LockInfo | None = None
        self._previous_env: str | None = None

    def acquire(self) -> RunDirLock:
        if self.info is not None:
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        me = LockInfo.mine()
        with _dir_guard(self.run_dir):
            for _ in range(3):
                try:
                    self._create(me)
                    break
                except FileExistsError:
                    held = _read_lock(self.path)
                    if held is not None:
                        msg = _busy_message(self.run_dir, held)
                        if msg:
                            raise RunDirBusy(msg) from None
                    with contextlib.suppress(FileNotFoundError):  # stale (or unreadable): take it over
                        self.path.unlink()
            else:
                raise RunDirBusy(f"run dir {self.run_dir}: could not take {self.path} (another process keeps creating it)")
        self.info = me
        self._previous_env = os.environ.get(OWNER_ENV)
        os.environ[OWNER_ENV] = me.token
        return self

    def _create(self, me: LockInfo) -> None:
        """Create the lock with its full contents, exclusively.

        The JSON goes to a temp file first and is hard-linked to ``.lock`` (``link`` fails with EEXIST
        exactly like ``O_CREAT|O_EXCL``), so no reader ever sees an empty or half-written lock. Where hard
        links are not supported, ``O_CREAT|O_EXCL`` and one write.
        """
        text = json.dumps(asdict(me))
        fd, tmp = _create_temp(self.path)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            try:
                os.link(tmp, self.path)
                return
            except FileExistsError:
                raise
            except OSError as err:
                if err.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
                    raise
            fd2 = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            try:
                os.write(fd2, text.encode())
                os.fsync(fd2)
            finally:
                os.close(fd2)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)

    def release(self) -> None:
        if self.info is None:
            return
        with _dir_guard(self.run_dir) if self.run_dir.is_dir() else contextlib.nullcontext():
            held = _read_lock(self.path)
            if held is not None and held.same_owner(self.info):
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
        if self._previous_env is None:
            os.environ.pop(OWNER_ENV, None)
        else:
            os.environ[OWNER_ENV] = self._previous_env
        self.info = None

    def __enter__(self) -> RunDirLock:
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.release()


# ---------------------------------------------------------------------------------------------- writes


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Replace ``path`` by ``text`` (UTF-8) atomically: temp file in the same directory, fsync, rename.

    Raises ``RunWriteError`` (one line: the file and the OS error) if any step fails; the old file, if
    any, is then untouched and no temp file is left behind.
    """
    path = Path(path)
    tmp: str | None = None
    try:
        fd, tmp = _create_temp(path)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as err:
        raise RunWriteError(f"cannot write {path}: {err.strerror or err}") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _create_temp(path: Path) -> tuple[int, str]:
    """A new temp file beside ``path``, opened for writing, with the mode a plain ``open`` would give
    (0o666 less the umask; ``tempfile.mkstemp`` would make it 0o600)."""
    for _ in range(100):
        tmp = str(path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, f"no free temp name beside {path}")


def atomic_write_json(path: str | os.PathLike[str], obj: Any, indent: int | None = 1) -> None:
    """``atomic_write_text(path, json.dumps(obj, indent=indent))``; NaN is written as JSON's ``NaN``."""
    atomic_write_text(path, json.dumps(obj, indent=indent))


def _exists(path: Path) -> bool:
    """``path.exists()`` that answers False instead of raising (e.g. ENAMETOOLONG)."""
    try:
        os.stat(path)
    except (OSError, ValueError):
        return False
    return True


def _too_long(path: Path) -> str | None:
    """The first component of ``path`` longer than its filesystem's NAME_MAX, as a message, else None."""
    for part in path.parts:
        name_len = len(os.fsencode(part))
        if name_len <= 255:  # NAME_MAX of every common filesystem; ask the filesystem only above it
            continue
        parent = path
        while not _exists(parent) and parent != parent.parent:
            parent = parent.parent
        try:
            limit = os.pathconf(parent, "PC_NAME_MAX")
        except (OSError, ValueError):
            limit = 255
        if name_len > limit:
            return f"run dir: the path component {part[:32]}... is {name_len} bytes long; the filesystem allows {limit} (shorten the name that made it)"
    return None


def check_writable(directory: str | os.PathLike[str]) -> Path:
    """Create ``directory`` if missing and check that files can be created in it; returns it.

    Raises ``ConfigError`` with one line (the path and what is wrong) if a component of the path is too
    long, is a file, or the directory is read-only or not writable by this user — checked by creating and
    removing a file, which also catches read-only mounts and root on a read-only filesystem.
    """
    path = Path(directory)
    msg = _too_long(path.absolute())
    if msg:
        raise ConfigError(msg)
    for parent in reversed([path, *path.parents]):
        if not _exists(parent):
            break
        if not parent.is_dir():
            raise ConfigError(f"run dir {path}: {parent} is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-check.")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        problems = {
            errno.EROFS: "is on a read-only filesystem", errno.EACCES: "is not writable", errno.EPERM: "is not writable",
            errno.ENOSPC: "is on a full disk", errno.ENOTDIR: "has a file where a directory should be",
            errno.ENAMETOOLONG: "has a name that is too long", errno.ENOENT: "cannot be created there (the filesystem has no such directory)",
        }
        what = problems.get(err.errno or 0, f"cannot be written ({err.strerror or err})")
        raise ConfigError(f"run dir {path} {what}") from None
    return path


def check_creatable(directory: str | os.PathLike[str]) -> Path:
    """Like ``check_writable`` but without creating ``directory`` itself: its names fit the filesystem,
    it is not a file, and its parent (created if missing) is writable. Returns it. Raises ``ConfigError``.

    For a directory someone else (Hydra) is about to create under a name that is not final yet.
    """
    path = Path(directory)
    msg = _too_long(path.absolute())
    if msg:
        raise ConfigError(msg)
    if _exists(path):
        return check_writable(path)
    check_writable(path.absolute().parent)
    return path
