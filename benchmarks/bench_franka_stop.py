"""Stopping time and distance of the Franka plugin's arms from the maximum speed, against the emulated FR3.

For each ``relative_dynamics_factor`` (default 0.2 and 1) and each way commands stop — ``watchdog`` (the
loop dies: nothing more is sent, the last motion runs out) and ``stop`` (``FrankaRobot.stop()``) — arm 0 is
driven at ``--speed`` (default 0.1 m/s, the plugin's default ``max_speed_m_s``) along its base x until the
robot echoes that commanded velocity, then commands stop. Printed, in robot time from the state read just
before the last command (tests/franky_sim_support.py ``measure_stop``): when the commanded EE velocity
reached zero, when the EE was within 0.1 mm of where it rests, and the distance it travelled. The
emulator (franky-sim 1.0.4 + dloctl.twin.fr3) aborts any stop that breaks the FR3's joint limits.

``--watchdog-periods`` sets the plugin's ``watchdog_periods`` (default: the plugin's own), the hold before
the watchdog's brake. Every run starts from franky-sim's start pose (arm 0 is driven back there first,
within 0.2 mm): the brake is joint-limited, so how far it reaches depends on the pose.

Run: ``python benchmarks/bench_franka_stop.py [--runs 3] [--speed 0.1] [--factors 0.2,1] [--watchdog-periods 3] [--how watchdog,stop]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from franky_sim_support import START_EE_POSITION_M, arm_params, measure_stop, return_to, start_sim  # noqa: E402  # the tests' franky-sim fixture

from dloctl import registry  # noqa: E402
from dloctl.conformance import scene_context  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--speed", type=float, default=0.1)
    ap.add_argument("--factors", default="0.2,1")
    ap.add_argument("--watchdog-periods", type=float, default=None, help="the plugin's watchdog_periods (default: its own)")
    ap.add_argument("--how", default="watchdog,stop", help="which stops to measure: watchdog, stop or both")
    args = ap.parse_args()
    hold = {} if args.watchdog_periods is None else {"watchdog_periods": args.watchdog_periods}
    server = start_sim(2)
    try:
        for factor in (float(f) for f in args.factors.split(",")):
            params = arm_params(server.hosts, factor, **hold)
            for how in args.how.split(","):
                for run in range(args.runs):
                    robot: Any = registry.build("robot", "franka", params, scene_context(2)[0])
                    robot.open()
                    return_to(robot, START_EE_POSITION_M)  # every run from franky-sim's start pose: the brake's reach depends on the pose
                    if run == 0 and how == "watchdog":
                        print(f"watchdog_periods: hold {robot.watchdog_s * 1e3:.0f} ms before the brake", flush=True)
                    try:
                        tw = np.zeros((2, 6))
                        tw[0, 0] = args.speed * (1 if run % 2 == 0 else -1)  # back and forth: the arm stays in its workspace
                        m = measure_stop(robot, tw, how)
                        print(f"factor {factor:3.1f} {how:8s} run {run}: from {m.speed_m_s:.3f} m/s: commanded zero after {m.commanded_zero_s * 1e3:6.1f} ms, "
                              f"at rest after {m.rest_s * 1e3:6.1f} ms, travelled {m.distance_m * 1e3:5.2f} mm; fault {robot.fault}", flush=True)
                    finally:
                        if robot.fault is not None:
                            robot.recover()
                        robot.close()
        for i in range(2):
            report = server.limits(i)
            print(f"arm {i}: FR3 joint-limit violations {len(report['violations'])}, peak shares {report['peak']}")
    finally:
        server.close()


if __name__ == "__main__":
    main()
