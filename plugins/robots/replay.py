"""Robot plugin ``replay``: the arms of a recording, for open-loop re-evaluation (``dloctl replay``).

``grippers()`` returns the gripper poses the recording measured at the current cycle; ``command()``
sends nothing: it keeps the twists (``commanded``, for the comparison with what was recorded) and
moves on to the next recorded cycle (the loop commands exactly once per cycle). ``wrenches()`` are the
recorded ones. It is a :class:`~dloctl.contracts.SimulatingRobot` whose ``world`` is the recording
(``markers()`` the recorded markers of the current cycle, ``shape`` the recorded initial shape, or the
initial markers on hardware), so the loop runs it under ``clock=sim`` as fast as it computes; it has no
model of the object, so it cannot ``place()`` the object (use ``task.initial=current``) or find
equilibria. Sources: a dloctl bag or run directory (``source``). Poses are rebuilt from the recorded
position and rotation vector (a record that carries ``gripper_rotations``, R row-major per arm, gives
the exact matrices). Without ``source`` the arms start at ``context.initial_poses`` or where they were
placed and follow the commanded twists exactly (a kinematic dry run, nothing sent anywhere).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dloctl.bag.reader import EndOfRecording, load_rows
from dloctl.contracts import PluginContext, Pose
from dloctl.errors import ConfigError
from dloctl.rod.so3 import exp_so3

__all__ = ["ReplayRobot", "ReplayRobotConfig", "RecordedWorld", "RecordedShape"]


@dataclass
class ReplayRobotConfig:
    source: str = ""  # a dloctl bag or run directory; "" = kinematic arms that follow the commands exactly


@dataclass
class RecordedShape:
    """A recorded shape: node positions p (N, 3) [m], world frame."""

    p: np.ndarray
    stable: bool = True


class RecordedWorld:
    """The recorded object as a :class:`~dloctl.contracts.SimulatedWorld`: markers of the current cycle."""

    def __init__(self, marker_s: np.ndarray, base: Pose | None) -> None:
        self.marker_s = marker_s
        self.shape: Any = None
        self.snaps = 0
        self.base = base
        self.current: np.ndarray = np.full((len(marker_s), 3), np.nan)

    def markers(self) -> np.ndarray:
        return self.current.copy()

    def end_poses(self, grippers: list[Pose]) -> tuple[Pose, Pose]:
        if len(grippers) == 2:
            return grippers[0], grippers[1]
        if self.base is None:
            raise ConfigError("robot=replay: one arm needs task.base_pose (the clamped s = 0 end)")
        return self.base, grippers[0]

    def equilibrium(self, start: Pose, end: Pose, guess: Any = None) -> Any:
        raise ConfigError("robot=replay: a recording has no model of the object (no equilibria); "
                          "use task.initial=current and task.target=points or file")


def _pose(row_pose: list[Any], rotation: list[Any] | None) -> Pose:
    v = np.array([np.nan if x is None else x for x in row_pose], dtype=float)
    R = np.asarray(rotation, dtype=float).reshape(3, 3) if rotation is not None else exp_so3(v[3:6])
    return Pose(v[:3].copy(), R)


class ReplayRobot:
    Config = ReplayRobotConfig

    def __init__(self, config: ReplayRobotConfig, context: PluginContext) -> None:
        self.config = config
        self.arms = context.arms
        self.world = RecordedWorld(np.asarray(context.marker_s, dtype=float), context.base_pose)
        self.commanded: list[np.ndarray] = []  # the twists the loop would have sent, per cycle
        self._poses: list[list[Pose]] = []
        self._markers: np.ndarray | None = None
        self._wrenches: list[np.ndarray | None] = []
        init = context.initial_poses
        self._static: list[Pose] | None = [Pose(np.array(p.p, dtype=float), np.array(p.R, dtype=float)) for p in init] if init else None
        self._k = 0
        self._last = 0  # the cycle whose command was taken last (wrenches() is read after command())
        self.stopped = False

    def open(self) -> None:
        """Read the recording (raises BagReadError, a ConfigError, naming the file or topic)."""
        if not self.config.source:
            return
        rec = load_rows(Path(self.config.source))
        if not rec.rows:
            raise ConfigError(f"robot=replay: {self.config.source} has no recorded cycles")
        arms = int(rec.setup.get("arms", len(rec.rows[0].get("grippers") or [])))
        if arms != self.arms:
            raise ConfigError(f"robot=replay: {self.config.source} was recorded with {arms} arms, the task has {self.arms} (task.arms)")
        for i, row in enumerate(rec.rows):
            grippers = row.get("grippers") or []
            if len(grippers) != self.arms:
                raise ConfigError(f"robot=replay: {self.config.source}: cycle {i} has {len(grippers)} gripper poses for {self.arms} arms")
            rots = row.get("gripper_rotations") or [None] * self.arms
            self._poses.append([_pose(g, r) for g, r in zip(grippers, rots, strict=True)])
            w = row.get("wrenches") or []
            self._wrenches.append(np.array(w, dtype=float) if len(w) == self.arms else None)
        nan = float("nan")
        self._markers = np.array([[[nan if c is None else c for c in p] for p in r.get("markers") or []] for r in rec.rows], dtype=float)
        if self._markers.ndim != 3 or self._markers.shape[1:] != (len(self.world.marker_s), 3):
            raise ConfigError(f"robot=replay: {self.config.source}: recorded markers do not match the object's "
                              f"{len(self.world.marker_s)} markers (object.markers)")
        shape = rec.setup.get("initial_shape")
        pts = np.asarray(shape, dtype=float) if shape else self._markers[0]
        self.world.shape = RecordedShape(pts)
        self.world.current = self._markers[0].copy()

    def _cycle(self) -> int:
        if self._k >= len(self._poses):
            raise EndOfRecording(f"end of recording {self.config.source}: its {len(self._poses)} cycles have been replayed")
        return self._k

    def grippers(self) -> list[Pose]:
        if not self._poses:
            if self._static is None:
                raise ConfigError("robot=replay without robot.params.source has no poses until place()")
            return [Pose(p.p.copy(), p.R.copy()) for p in self._static]
        return [Pose(p.p.copy(), p.R.copy()) for p in self._poses[self._cycle()]]

    def command(self, twists: np.ndarray, dt_s: float) -> None:
        """Keep the twists (nothing is sent) and move to the next recorded cycle; without a recording
        the static arms follow the twists exactly for ``dt_s`` (a kinematic dry run)."""
        tw = np.array(twists, dtype=float).reshape(self.arms, 6)
        self.commanded.append(tw)
        self._last = self._k
        if self._poses:
            self._k += 1
            if self._markers is not None and self._k < len(self._markers):
                self.world.current = self._markers[self._k].copy()
        elif self._static is not None and not self.stopped:
            self._static = [Pose(p.p + tw[i, :3] * dt_s, exp_so3(tw[i, 3:] * dt_s) @ p.R) for i, p in enumerate(self._static)]

    def hold(self) -> None:
        """Nothing to hold: the recorded arms move as they were recorded."""

    def stop(self) -> None:
        self.stopped = True

    def wrenches(self) -> np.ndarray | None:
        if not self._wrenches or self._last >= len(self._wrenches):
            return None
        w = self._wrenches[self._last]
        return None if w is None else w.copy()

    def place(self, poses: list[Pose]) -> None:
        if self._poses:
            raise ConfigError("robot=replay: the recording fixes the gripper poses; use task.initial=current")
        if len(poses) != self.arms:
            raise ConfigError(f"robot=replay: place() got {len(poses)} poses for {self.arms} arms")
        self._static = [Pose(np.asarray(p.p, dtype=float).copy(), np.asarray(p.R, dtype=float).copy()) for p in poses]
        self.stopped = False

    def close(self) -> None:
        """Nothing to release."""
