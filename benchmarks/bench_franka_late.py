"""A command that comes later than the watchdog's hold, against the emulated FR3: what it costs a running arm.

Each motion the Franka plugin sends holds its twist for ``watchdog_periods`` control periods (robot time),
then brakes. A loop that is late by more than the hold therefore brakes its arms until the late command
arrives, and that command ramps them back up: a dip in speed, and a switch from the brake to a twist
that no normal cycle makes. This benchmark drives arm 0 at ``--speed`` along its base x (the loop's
pattern, one command per period, from franky-sim's start pose each time), and every ``--every`` cycles holds the next command back until the
robot's clock has passed the hold by each of ``--lates`` ms. Printed per late command: the lowest commanded
EE speed the robot echoed (O_dP_EE_c) between that command and the arm's return to speed, and the dip
below the speed; at the end, the emulator's joint-limit violations (franky-sim 1.0.4 + dloctl.twin.fr3
abort a motion that breaks the FR3's joint limits with the reflex a real arm raises) and the plugin's fault.

Run: ``python benchmarks/bench_franka_late.py [--watchdog-periods 3] [--factors 0.2,1] [--lates 1,3,6,12] [--speed 0.1]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from franky_sim_support import START_EE_POSITION_M, arm_params, ee_state, return_to, start_sim  # noqa: E402  # the tests' franky-sim fixture

from dloctl import registry  # noqa: E402
from dloctl.conformance import scene_context  # noqa: E402


def _state(robot: Any) -> tuple[float, float]:
    """Arm 0's (robot time [s], commanded EE speed [m/s])."""
    t, _, c = ee_state(robot, 0)
    return t, c


def _cycle(robot: Any, tw: np.ndarray, dt_s: float) -> None:
    t0 = time.perf_counter()
    robot.grippers()
    robot.command(tw, dt_s)
    time.sleep(max(0.0, dt_s - (time.perf_counter() - t0)))


def late_commands(robot: Any, speed: float, lates_ms: list[float], every: int, direction: float, home: Any, dt_s: float = 0.01,
                  timeout_s: float = 120.0) -> list[tuple[float, float]]:
    """(late [ms], lowest echoed commanded speed [m/s]) for each late command; before each, the arm is
    driven back to ``home`` (the brake's reach depends on the pose) and then runs at ``speed`` along its
    base x (sign ``direction``)."""
    tw = np.zeros((2, 6))
    tw[0, 0] = direction * speed
    deadline = time.monotonic() + timeout_s
    out = []
    hold_s = robot.watchdog_s
    for late in lates_ms:
        return_to(robot, home)
        while abs(_state(robot)[1] - speed) > 1e-4 * speed and time.monotonic() < deadline:
            _cycle(robot, tw, dt_s)
        for _ in range(every):
            _cycle(robot, tw, dt_s)
        t_c, _ = _state(robot)
        robot.grippers()
        robot.command(tw, dt_s)  # the last command on time
        lowest = speed
        while True:  # hold the next one back until the robot's clock is past the hold by `late`
            t, c = _state(robot)
            lowest = min(lowest, c)
            if t >= t_c + hold_s + late * 1e-3 or time.monotonic() > deadline:
                break
            time.sleep(0.0002)
        robot.grippers()
        robot.command(tw, dt_s)  # the late one
        while time.monotonic() < deadline:  # back at speed
            t, c = _state(robot)
            lowest = min(lowest, c)
            if abs(c - speed) < 1e-4 * speed and t > t_c + hold_s + late * 1e-3 + 0.01:
                break
            _cycle(robot, tw, dt_s)
        out.append((late, lowest))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=0.1)
    ap.add_argument("--factors", default="0.2,1")
    ap.add_argument("--lates", default="1,3,6,12,30,50,80", help="how late each held-back command is past the hold [ms, robot time]")
    ap.add_argument("--every", type=int, default=5, help="cycles on time between two late commands")
    ap.add_argument("--watchdog-periods", type=float, default=None, help="the plugin's watchdog_periods (default: its own)")
    args = ap.parse_args()
    hold = {} if args.watchdog_periods is None else {"watchdog_periods": args.watchdog_periods}
    lates = [float(x) for x in args.lates.split(",")]
    server = start_sim(2)
    try:
        for factor in (float(f) for f in args.factors.split(",")):
            params = arm_params(server.hosts, factor, **hold)
            before = len(server.limits(0)["violations"])
            for run, direction in enumerate((1.0, -1.0)):  # out and back: the arm stays in its workspace
                robot: Any = registry.build("robot", "franka", params, scene_context(2)[0])
                robot.open()
                try:
                    if run == 0:
                        print(f"factor {factor:3.1f}: hold {robot.watchdog_s * 1e3:.0f} ms", flush=True)
                    for late, lowest in late_commands(robot, args.speed, lates, args.every, direction, START_EE_POSITION_M):
                        print(f"factor {factor:3.1f} run {run}: {late:5.1f} ms past the hold: lowest commanded speed "
                              f"{lowest * 1e3:6.1f} mm/s, dip {(args.speed - lowest) * 1e3:5.1f} mm/s; fault {robot.fault}", flush=True)
                finally:
                    if robot.fault is not None:
                        robot.recover()
                    robot.close()
            report = server.limits(0)
            print(f"factor {factor:3.1f}: arm 0 FR3 joint-limit violations {len(report['violations']) - before}, peak shares {report['peak']}", flush=True)
    finally:
        server.close()


if __name__ == "__main__":
    main()
