"""Dual-arm command skew and the loop-thread cost of FrankaRobot.command(), against franky-sim.

Drives the plugin at 100 Hz (the loop's pattern: grippers(), command(), sleep) on two franky-sim arms
for ``--cycles`` cycles and prints:

- skew: per cycle, the time between arm 0's and arm 1's motion leaving ``Robot.move`` (the plugin
  builds both motions first, then issues them back to back) [us]: median, p99, max;
- command(): its wall time on the loop thread [us]: median, p99, max; and grippers()'s;
- the reference measured in the same run: one bare ``franky.Robot.move(CartesianVelocityMotion,
  asynchronous=True)`` call on one arm [us], and the ratio skew / reference (1.0: the skew is one move call).

Run: ``python benchmarks/bench_franka.py [--cycles 500]`` (needs the dev extra: franky-control, franky-sim).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from franky_sim_support import ARM_SPACING_M, start_sim  # noqa: E402  # the tests' franky-sim fixture

from dloctl import registry  # noqa: E402
from dloctl.conformance import scene_context  # noqa: E402


def _stats(x: np.ndarray) -> str:
    return f"median {np.median(x):8.1f}  p99 {np.percentile(x, 99):8.1f}  max {np.max(x):8.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=500)
    args = ap.parse_args()
    server = start_sim(2)
    try:
        params = {"realtime": "ignore", "arms": [
            {"host": server.hosts[0], "holds": "s0", "relative_dynamics_factor": 1.0},
            {"host": server.hosts[1], "holds": "sL", "base_pose": [0.0, ARM_SPACING_M, 0.0, 0.0, 0.0, 0.0], "relative_dynamics_factor": 1.0}]}
        robot = registry.build("robot", "franka", params, scene_context(2)[0])
        robot.open()
        import franky

        skew, cmd, grip = [], [], []
        tw = np.zeros((2, 6))
        for k in range(args.cycles):
            tw[:, 0] = 0.01 * np.sin(2 * np.pi * k / 200)  # back and forth, 1 mm amplitude
            t0 = time.perf_counter()
            robot.grippers()
            t1 = time.perf_counter()
            robot.command(tw, 0.01)
            t2 = time.perf_counter()
            grip.append(t1 - t0)
            cmd.append(t2 - t1)
            skew.append(abs(robot.command_times_s[1] - robot.command_times_s[0]))
            time.sleep(max(0.0, 0.01 - (time.perf_counter() - t0)))
        robot.stop()
        one = robot._arms[0].robot  # the reference: bare franky calls on one arm, same session
        ref = []
        for k in range(args.cycles):
            t0 = time.perf_counter()
            one.move(franky.CartesianVelocityMotion(franky.Twist([0.01 * np.sin(2 * np.pi * k / 200), 0, 0], [0, 0, 0]), franky.Duration(30)),
                     asynchronous=True)
            ref.append(time.perf_counter() - t0)
            time.sleep(0.01)
        one.join_motion(5.0)
        robot.close()
    finally:
        server.close()
    us = 1e6
    skew_a, ref_a = np.array(skew) * us, np.array(ref) * us
    print(f"cycles: {args.cycles} at 100 Hz, two franky-sim arms on loopback")
    print(f"skew between the two arms' commands [us]:   {_stats(skew_a)}")
    print(f"command() on the loop thread [us]:          {_stats(np.array(cmd) * us)}")
    print(f"grippers() on the loop thread [us]:         {_stats(np.array(grip) * us)}")
    print(f"reference: one bare franky move() [us]:     {_stats(ref_a)}")
    print(f"ratio median skew / median move():          {np.median(skew_a) / np.median(ref_a):.2f}")


if __name__ == "__main__":
    main()
