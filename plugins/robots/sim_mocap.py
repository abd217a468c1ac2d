"""``robot.params.mocap``: the simulated object's markers streamed over NatNet, as Motive would.

With ``serve: true`` the ``sim_rod`` robot starts a :class:`dloctl.natnet.server.MotiveEmulator` in its
``open()`` that streams the true object's markers (world frame, converted to Motive's y-up frame) and,
as foreign markers, a rigid body of four markers on each gripper, 4–6 cm beside the rod end; so
``dloctl run robot=sim_rod perception=optitrack clock=realtime`` closes the loop over real UDP sockets
(hardware-in-the-loop rehearsal of the perception path). Faults as the emulator has them: occlusion
bursts, ghost markers, id reshuffles, dropped frames, latency and jitter. The perception is told where to
connect by its own ``perception.params.server`` / ``command_port`` (same values as here).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from dloctl.validation import spec

__all__ = ["MocapServeConfig", "NatNetVersion", "start_mocap", "gripper_body_offsets"]

IPV4 = r"^(25[0-5]|2[0-4]\d|1?\d?\d)(\.(25[0-5]|2[0-4]\d|1?\d?\d)){3}$"


class NatNetVersion(StrEnum):
    v3_0 = "3.0"
    v3_1 = "3.1"
    v4_0 = "4.0"
    v4_1 = "4.1"
    v4_2 = "4.2"


@dataclass
class MocapServeConfig:
    """The emulated Motive server of a simulated cell (off by default)."""

    serve: bool = False
    version: NatNetVersion = NatNetVersion.v4_1
    rate_hz: float = spec(240.0, ge=120.0, le=360.0, unit="Hz", why="Motive's frame rate")
    host: str = spec("127.0.0.1", pattern=IPV4, why="an IPv4 address of this machine (loopback for rehearsals)")
    command_port: int = spec(1510, ge=1, le=65535, why="the NatNet command port (perception.params.command_port)")
    multicast_group: str = spec("", pattern=rf"^$|{IPV4}", why="an IPv4 multicast group, or empty: unicast only")
    occlusion_rate_hz: float = spec(0.0, ge=0, le=100.0, unit="1/s", why="occlusion bursts started per second")
    occlusion_frames: int = spec(12, ge=1, le=10000, why="frames each burst hides one marker")
    ghosts: int = spec(0, ge=0, le=20, why="ghost markers added to each frame")
    reshuffle_rate_hz: float = spec(0.0, ge=0, le=100.0, unit="1/s", why="id reshuffles per second")
    drop_probability: float = spec(0.0, ge=0, lt=1.0, why="probability that a frame is not sent")
    latency_s: float = spec(0.002, ge=0, le=1.0, unit="s", why="camera mid-exposure to transmit")
    jitter_s: float = spec(0.0, ge=0, le=1.0, unit="s", why="extra random delay before each send, up to this")
    gripper_bodies: bool = True


def gripper_body_offsets() -> np.ndarray:
    """(4, 3) marker offsets of a gripper's rigid body in the gripper frame [m]: beside the rod end, off
    its axis (local z), never on the cable."""
    return np.array([[0.05, 0.0, -0.02], [0.05, 0.03, -0.02], [0.06, -0.02, -0.03], [0.04, 0.0, -0.05]])


def start_mocap(cfg: MocapServeConfig, markers: Any, grippers: Any, seed: int) -> Any:
    """Start the emulator streaming ``markers()`` ((n, 3) world [m]) with the rigid bodies of
    ``grippers()`` (list of poses) as foreign markers; returns it (``stop()`` it), or None if not served.
    Raises HardwareError if its port cannot be bound."""
    if not cfg.serve:
        return None
    from dloctl.natnet.server import Faults, MotiveEmulator

    offsets = gripper_body_offsets()

    def foreign() -> np.ndarray:
        return np.vstack([g.p + offsets @ g.R.T for g in grippers()])

    version = tuple(int(x) for x in NatNetVersion(cfg.version).value.split("."))
    faults = Faults(occlusion_rate_hz=cfg.occlusion_rate_hz, occlusion_frames=cfg.occlusion_frames, ghosts=cfg.ghosts,
                    reshuffle_rate_hz=cfg.reshuffle_rate_hz, drop_probability=cfg.drop_probability, latency_s=cfg.latency_s,
                    jitter_s=cfg.jitter_s, seed=seed)
    emu = MotiveEmulator(markers, version=(version[0], version[1]), rate_hz=cfg.rate_hz, host=cfg.host, command_port=cfg.command_port,
                         multicast_group=cfg.multicast_group or None, faults=faults, foreign=foreign if cfg.gripper_bodies else None)
    return emu.start()
