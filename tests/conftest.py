"""Fixtures shared by test modules (plain helpers live in loop_helpers.py and franky_sim_support.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.fixture(scope="module")
def sim() -> Iterator[object]:
    """Two emulated FR3s (franky-sim behind the FCI emulator) on loopback for a test module."""
    from franky_sim_support import start_sim

    server = start_sim(2)
    try:
        yield server
    finally:
        server.close()


# --- the digital-twin tests have the machine to themselves --------------------------------------------
# A twin trial runs franky-sim's two arms at 1 kHz, the Motive emulator and the loop's libfranka threads on
# the same two cores as the rest of the suite. Beside a CPU-heavy test on the other xdist worker, libfranka
# measured a control_command_success_rate of 0.53 (the plugin's limit is 0.8) and the trial stopped: the
# limit is right, the machine was busy. So a test marked ``twin`` runs alone: it takes a file lock
# exclusively, every other test takes it shared for its whole protocol (setup, call, teardown), and a gate
# lock keeps a waiting twin test from being starved by the other worker's next tests. The twin tests are
# collected last, so they run together at the end of the real-time group's worker (xdist dispatches that
# group, the largest scope, first): the other worker waits once, for their 1.5-3 min, not between each.
# A pytest started inside a test would inherit PYTEST_XDIST_TESTRUNUID and share these locks: none does.

import fcntl  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

_LOCKS: list[Path] = []


def _lock_dir() -> Path:
    """One directory per pytest session, shared by its xdist workers (the controller's run id), decided
    once per process (a test that changes TMPDIR does not split the lock)."""
    if not _LOCKS:
        session = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
        d = Path(tempfile.gettempdir()) / f"dloctl-tests-{session}"
        d.mkdir(exist_ok=True)
        _LOCKS.append(d)
    return _LOCKS[0]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # stable: the tests marked long first, twin tests last. With --dist loadgroup xdist hands out the
    # largest group first (the 60 real-time tests, one worker) and the next scopes in this order, so the
    # other worker starts with the two long tests: two streams of similar length from the start, and no
    # long test left to run alone at the end
    items.sort(key=lambda item: (item.get_closest_marker("twin") is not None, item.get_closest_marker("long") is None))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    exclusive = item.get_closest_marker("twin") is not None
    d = _lock_dir()
    with open(d / "gate", "a+") as gate, open(d / "machine", "a+") as machine:
        if exclusive:
            fcntl.flock(gate, fcntl.LOCK_EX)  # no new test starts on the other worker ...
            fcntl.flock(machine, fcntl.LOCK_EX)  # ... and the one running there finishes first
        else:
            fcntl.flock(gate, fcntl.LOCK_SH)
            fcntl.flock(machine, fcntl.LOCK_SH)
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(machine, fcntl.LOCK_UN)
            fcntl.flock(gate, fcntl.LOCK_UN)
