"""Compile (or load from numba's cache) every kernel a trial runs before any device opens.

numba compiles an ``@njit`` kernel on its first call, or loads it from the cache (``dloctl._cache``).
A trial against real arms would otherwise do that in its first cycle — on a fresh install ~27 s of
stale frames and held arms before the loop runs (issue 26), and ~1 s of cache loading on every later
start. :func:`warm_up` runs, before the trial is built, a short *simulated* copy of it: the same object,
controller, estimator and Jacobian on the simulated rod (``robot=sim_rod``, ``perception=sim``,
``clock=sim``, a random task with the same arms, :data:`WARM_ITERATIONS` iterations, no sinks). That
calls every kernel the real trial's estimator, Jacobian, control law and guards call, with the same
argument types, so they are all compiled or loaded once the real trial starts (the marker tracker's
kernel is warmed when the tracker is built, :class:`dloctl.tracking.MarkerTracker`). It prints one line
on stderr while it runs (:func:`announce`).

Only real-time trials are warmed (:func:`needs_warm_up`): a simulated clock does not care how long its
first cycle takes. A warm-up that fails (a configuration the simulated copy cannot run) is reported in
one line and the trial goes on: its first cycle then compiles what is left, as before.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import os
import sys
import time
from collections.abc import Callable
from typing import Any

__all__ = ["WARM_ITERATIONS", "needs_warm_up", "announce", "warm_up", "cache_is_warm"]

WARM_ITERATIONS = 2  # cycle 0 (the estimator's t = 0 search, the first Jacobian and law step) and one update
_SIMULATING = ("sim_rod", "der_rod")  # the built-in simulating robots (their trials may run clock=realtime too)


def needs_warm_up(rc: Any) -> bool:
    """True when ``rc`` (a RunConfig) runs on the real-time clock: ``clock=realtime``, or ``auto`` with a
    robot that does not simulate."""
    clock = str(getattr(rc.clock, "value", rc.clock))
    return clock in ("realtime", "frame") or (clock == "auto" and rc.robot.name not in _SIMULATING)


def cache_is_warm() -> bool:
    """True if numba's cache directory (``NUMBA_CACHE_DIR``, set by :mod:`dloctl._cache`) holds dloctl's
    rod kernels already (an index file of ``dloctl/rod/kernels.py``): the warm-up only loads them."""
    root = os.environ.get("NUMBA_CACHE_DIR", "")
    return bool(root) and bool(glob.glob(os.path.join(glob.escape(root), "**", "kernels.*.nbi"), recursive=True))


def announce(warm: bool, say: Callable[[str], None]) -> None:
    """The line shown while the warm-up runs."""
    if warm:
        say("dloctl: loading the compiled rod kernels before the devices open...")
    else:
        say("dloctl: compiling the rod kernels before the devices open (first run, ~30 s)...")


def _simulated_copy(rc: Any) -> Any:
    """A RunConfig that runs ``rc``'s controller, estimator and Jacobian on the simulated rod for
    :data:`WARM_ITERATIONS` iterations: a random task with ``rc``'s arms (and one-arm base pose), no UI,
    no recording, no viewer."""
    from dloctl.config import ClockKind, PluginChoice, RecordKind, TaskConfig, UiKind, VizConfig

    task = TaskConfig(name=rc.task.name, arms=rc.task.arms, base_pose=list(rc.task.base_pose), max_iterations=WARM_ITERATIONS)
    return dataclasses.replace(rc, task=task, robot=PluginChoice("sim_rod", {}), perception=PluginChoice("sim", {"noise_std_m": 0.0}),
                               clock=ClockKind.sim, ui=UiKind.none, record=RecordKind.none, viz=VizConfig(), run_dir="")


def warm_up(rc: Any, say: Callable[[str], None] | None = None) -> float:
    """Run the simulated copy of ``rc`` (module docstring) if ``rc`` is a real-time trial; returns the
    wall time it took [s] (0.0 when not needed). Never raises for the copy's own failure (it says so in
    one line); an interrupt while it runs (Ctrl-C, SIGTERM: the copy ends ``interrupted``) is raised as
    KeyboardInterrupt, so the real trial is not started."""
    if not needs_warm_up(rc):
        return 0.0
    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    announce(cache_is_warm(), say)
    t0 = time.perf_counter()
    from dloctl.errors import DloctlError
    from dloctl.loop.runner import build_trial

    trial = None
    try:
        trial = build_trial(_simulated_copy(rc), [])
        summary = trial.run()
        if summary.status == "interrupted":  # the trial turns a Ctrl-C / SIGTERM into its summary: it is the user's
            raise KeyboardInterrupt(summary.reason)
        if summary.status == "error":
            say(f"dloctl: the kernels' warm-up ended in an error ({summary.reason}); the first cycle compiles what is left")
    except (DloctlError, ValueError, ArithmeticError) as err:
        say(f"dloctl: the kernels' warm-up could not run ({err}); the first cycle compiles what is left")
    finally:
        if trial is not None:
            with contextlib.suppress(Exception):  # the simulated robot: nothing real to stop
                trial.plugins.robot.close()
    return time.perf_counter() - t0
