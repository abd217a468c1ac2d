"""The ``optitrack`` perception plugin against the Motive emulator on loopback: config validation
(the transform must be a proper rotation), the frames decode to the emulator's markers within float32
precision with the transform applied, dropped frames are counted, a stalled stream stops updating
``seq`` and goes NaN, ids reshuffled by Motive never swap control points, the marker-set mode, and the
errors of open()."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from dloctl_plugins.perception.optitrack import OptiTrackConfig, OptiTrackFrame, OptiTrackPerception
from natnet_samples import VERSIONS
from test_natnet_client import free_port, random_group, wait_for

from dloctl import conformance, registry
from dloctl.contracts import Frame, PluginContext
from dloctl.errors import ConfigError, HardwareError
from dloctl.natnet.server import Y_UP_TO_Z_UP, Faults, MotiveEmulator

MARKER_S = np.array([0.2, 0.4, 0.6])
START = [0.0, 0.0, 0.3]


def cable(phase: float = 0.0) -> np.ndarray:
    """World positions of the 3 markers of a cable starting near START (gaps 0.2 m, straight along x)."""
    x = MARKER_S * 0.98
    return np.column_stack([x, 0.01 * np.sin(phase + 3 * x), 0.3 - 0.02 * np.sin(np.pi * x / 0.6)])


def context() -> PluginContext:
    ctx, _ = conformance.scene_context()
    ctx.marker_s = MARKER_S.copy()
    return ctx


def build(emu: MotiveEmulator | None, **params: object) -> OptiTrackPerception:
    p: dict[str, object] = {"start_point": START, "acquire_timeout_s": 10.0}
    if emu is not None:
        p["command_port"] = emu.command_port
    p.update(params)
    perception = registry.build("perception", "optitrack", p, context())
    assert isinstance(perception, OptiTrackPerception)
    return perception


class Moving:
    """A source with a new shape at every call."""

    def __init__(self, fn: Callable[[int], np.ndarray]) -> None:
        self.fn = fn
        self.calls = 0
        self.lock = threading.Lock()

    def __call__(self) -> np.ndarray:
        with self.lock:
            self.calls += 1
            return self.fn(self.calls)


def truth(emu: MotiveEmulator, frame_number: int) -> np.ndarray:
    world = emu.truth(frame_number)
    assert world is not None
    return world


# --- config ---------------------------------------------------------------------------------------------

def test_default_transform_maps_motive_y_up_to_world_z_up() -> None:
    p = build(None)
    assert np.allclose(p.R @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]) and np.allclose(p.R, Y_UP_TO_Z_UP)


@pytest.mark.parametrize(("rotation", "match"), [
    ([1, 0, 0, 0, 1, 0, 0, 0, -1], "reflection"),
    ([1, 0, 0, 0, 0.9, 0, 0, 0, 1], "not orthonormal"),
])
def test_transform_must_be_a_proper_rotation(rotation: list[float], match: str) -> None:
    with pytest.raises(ConfigError, match=rf"perception\.params\.rotation .* is (a )?{match}"):
        build(None, rotation=[float(x) for x in rotation])


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match="marker_set is empty"):
        build(None, markers="marker_set")
    with pytest.raises(ConfigError, match="start_point must be empty or"):
        build(None, start_point=[1.0, 2.0])
    with pytest.raises(ConfigError, match="server_address"):
        build(None, server_address="motive.local")
    with pytest.raises(ConfigError, match="natnet_version"):
        build(None, natnet_version="5.0")
    with pytest.raises(ConfigError, match=r"perception\.params\.tracker_max_jump_m"):
        build(None, tracker_max_jump_m=-1.0)
    assert build(None, tracker_max_jump_m=0.01).tracker.config.max_jump_m == 0.01


def test_conformance_without_a_server() -> None:
    assert conformance.check_plugin("perception", "optitrack") == []
    p = build(None)
    f = p.read(1.5)
    assert isinstance(f, Frame) and f.seq == 0 and f.stamp_s == 1.5 and np.all(np.isnan(f.markers))
    p.close()
    p.close()


@pytest.mark.parametrize("arms", [2, 1])
def test_conformance_with_a_server(arms: int) -> None:
    """The full conformance check (open, read, close) against an emulator of the standard scene
    (s = 0 at the origin, markers at 0.2, 0.4, 0.6 m along +x); with one arm the clamped base gives
    the tracker its start point, with two it is configured."""
    pts = np.column_stack([MARKER_S * 0.97, np.zeros(3), np.zeros(3)])
    with MotiveEmulator(lambda: pts) as emu:
        params: dict[str, object] = {"command_port": emu.command_port}
        if arms == 2:
            params["start_point"] = [0.0, 0.0, 0.0]
        assert conformance.check_plugin("perception", "optitrack", params, arms=arms, open_device=True) == []


# --- through the emulator -------------------------------------------------------------------------------

@pytest.mark.parametrize("version", [(3, 0), (4, 1), (4, 2)])
def test_frames_are_the_emulators_markers_in_the_world_frame(version: tuple[int, int]) -> None:
    src = Moving(lambda k: cable(0.05 * k))  # moving: a new shape every frame
    R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # another proper rotation
    t = np.array([0.5, -0.25, 0.125])
    with MotiveEmulator(src, version=version, rate_hz=240, mocap_to_world=(R, t), record_sends=True) as emu:
        p = build(emu, rotation=R.reshape(-1).tolist(), translation_m=t.tolist())
        p.open()
        try:
            seqs = []
            for _ in range(15):
                time.sleep(0.01)
                f = p.read(100.0)
                assert isinstance(f, OptiTrackFrame)
                seqs.append(f.seq)
                truth_ = truth(emu, f.frame_number)
                # world -> mocap (float32 on the wire) -> world: one float32 rounding of coordinates < 1 m
                assert np.abs(f.markers - truth_).max() <= 4 * 2.0**-24 * 2.0
                assert f.stamp_s < 100.0 and np.isfinite(f.latency_s) and f.latency_s > 0
        finally:
            p.close()
    assert seqs == sorted(seqs) and seqs[-1] > seqs[0]


def test_multicast_transport() -> None:
    with MotiveEmulator(lambda: cable(), version=(4, 1), multicast_group=random_group()) as emu:
        p = build(emu, transport="multicast", local_interface="127.0.0.1")
        p.open()
        try:
            assert p._client is not None and p._client.multicast
            assert wait_for(lambda: p.read(0.0).seq >= 3)
            assert np.abs(p.read(0.0).markers - cable()).max() < 1e-6
        finally:
            p.close()


def test_dropped_frames_are_counted() -> None:
    with MotiveEmulator(lambda: cable(), version=(4, 1), rate_hz=300, faults=Faults(drop_probability=0.25, seed=3)) as emu:
        p = build(emu)
        p.open()
        try:
            total = 0
            for _ in range(40):
                time.sleep(0.005)
                total += p.read(0.0).dropped
            assert p._client is not None
            st = p._client.stats()
            total += p.read(0.0).dropped
            assert total == p._client.stats().dropped >= st.dropped > 0
        finally:
            p.close()


def test_a_stalled_stream_stops_seq_then_goes_nan() -> None:
    with MotiveEmulator(lambda: cable()) as emu:
        p = build(emu, stale_timeout_s=0.05)
        p.open()
        try:
            assert wait_for(lambda: p.read(0.0).seq >= 2)
            emu.paused.set()
            time.sleep(0.1)
            a = p.read(10.0)
            time.sleep(0.05)
            b = p.read(10.1)
            assert a.seq == b.seq > 0
            assert np.all(np.isnan(b.markers))
            assert b.stamp_s < 10.1 - 0.05  # its age keeps growing: the supervisor's stale stop sees it
            emu.paused.clear()
            assert wait_for(lambda: p.read(0.0).seq > b.seq)
            assert np.all(np.isfinite(p.read(0.0).markers))
        finally:
            p.close()


def test_id_reshuffles_and_ghosts_never_swap_control_points() -> None:
    src = Moving(lambda k: cable(0.02 * k))
    faults = Faults(reshuffle_rate_hz=60.0, ghosts=2, ghost_spread_m=0.08, occlusion_rate_hz=10.0, occlusion_frames=5, seed=11)
    with MotiveEmulator(src, version=(4, 1), rate_hz=240, faults=faults, record_sends=True) as emu:
        p = build(emu)
        p.open()
        try:
            checked = exact = 0
            for _ in range(60):
                time.sleep(0.005)
                f = p.read(0.0)
                assert isinstance(f, OptiTrackFrame)
                truth_ = truth(emu, f.frame_number)
                seen = np.isfinite(f.markers).all(axis=1)
                err = np.linalg.norm(f.markers[seen] - truth_[seen], axis=1)
                # never another control point's marker (gaps 0.2 m: a swap would be off by >= 0.19 m); a
                # ghost that lands inside the gate of a hidden point's prediction can be taken for it for
                # a frame (docs/tracking.md: what the tracker cannot do), so most, not all, are exact
                assert np.all(err < 0.1), err
                checked += int(seen.sum())
                exact += int(np.count_nonzero(err < 1e-5))
            assert checked > 60 and exact >= 0.95 * checked, (exact, checked)
            assert emu._state is not None and emu._state.reshuffles > 0
        finally:
            p.close()


def test_marker_set_mode() -> None:
    with MotiveEmulator(lambda: cable(), version=(4, 0)) as emu:
        p = build(emu, markers="marker_set", marker_set="cable")
        p.open()
        try:
            assert wait_for(lambda: p.read(0.0).seq >= 2)
            assert np.abs(p.read(0.0).markers - cable()).max() < 1e-6
        finally:
            p.close()
        with pytest.raises(ConfigError, match=r"marker_set 'rope' is not a marker set of the server; it has: cable, all"):
            build(emu, markers="marker_set", marker_set="rope").open()
    with (MotiveEmulator(lambda: np.vstack([cable(), [[1.0, 1.0, 1.0]]])) as emu,
          pytest.raises(ConfigError, match="has 4 markers but the object has 3 control points")):
        build(emu, markers="marker_set", marker_set="cable").open()


def test_open_errors() -> None:
    with pytest.raises(HardwareError, match="server_address, command_port"):
        build(None, command_port=free_port(), timeout_s=0.1).open()
    with MotiveEmulator(lambda: cable(), version=(3, 1)) as emu, pytest.raises(HardwareError, match="natnet_version is 4.2"):
        build(emu, natnet_version="4.2").open()
    with MotiveEmulator(lambda: cable()[:2]) as emu, pytest.raises(HardwareError, match="could not be ordered"):  # a marker short
        build(emu, acquire_timeout_s=0.3).open()
    with MotiveEmulator(lambda: cable()) as emu:
        emu.paused.set()
        with pytest.raises(HardwareError, match="no frame from 127.0.0.1 within acquire_timeout_s"):
            build(emu, acquire_timeout_s=0.2).open()


def test_foreign_rigid_body_markers_are_excluded() -> None:
    gripper = np.array([[0.0, 0.0, 0.3], [0.01, 0.0, 0.31], [0.0, 0.012, 0.3]])  # at the s = 0 end
    with MotiveEmulator(lambda: cable(), version=(4, 1), foreign=lambda: gripper) as emu:
        p = build(emu)
        p.open()
        try:
            assert wait_for(lambda: p.read(0.0).seq >= 3)
            f = p.read(0.0)
            assert np.abs(f.markers - cable()).max() < 1e-6
            assert p._rigid_ids == {1}
        finally:
            p.close()


def test_every_version_round_trips_through_the_plugin() -> None:
    for version in VERSIONS:
        with MotiveEmulator(lambda: cable(), version=version) as emu:
            p = build(emu, natnet_version=f"{version[0]}.{version[1]}")
            p.open()
            try:
                assert wait_for(lambda p=p: p.read(0.0).seq >= 1)  # type: ignore[misc]
                assert np.abs(p.read(0.0).markers - cable()).max() < 1e-6
            finally:
                p.close()


def test_config_dataclass_is_the_registered_one() -> None:
    assert OptiTrackPerception.Config is OptiTrackConfig


# --- the commands ---------------------------------------------------------------------------------------

STEEL_S = np.array([0.16, 0.32, 0.48, 0.64])  # conf/object/steel_cable.yaml


def test_capture_target_writes_a_target_file_the_task_can_read(tmp_path) -> None:
    import json

    from dloctl.commands.mocap import capture_target_main
    from dloctl.targets import read_target_file

    rng = np.random.default_rng(4)
    shape = np.column_stack([STEEL_S * 0.97, 0.01 * STEEL_S, 0.3 + 0.0 * STEEL_S])
    noise = 2e-4
    with MotiveEmulator(lambda: shape + rng.normal(0.0, noise, shape.shape), version=(4, 1), rate_hz=240) as emu:
        out = tmp_path / "taught.yaml"
        code = capture_target_main([str(out), "object=steel_cable", f"perception.params.command_port={emu.command_port}",
                                    "perception.params.start_point=[0.0,0.0,0.3]", "--duration", "0.3"])
    assert code == 0
    doc = json.loads(out.read_text())
    pts = read_target_file(str(out), "steel_cable", STEEL_S)
    n = doc["frames"]
    assert n >= 10
    # the mean of n frames of N(0, noise) per axis: within 5 standard errors of the true shape
    assert np.abs(pts - shape).max() < 5 * noise / np.sqrt(n)
    # spread: RMS 3-D distance from the mean, sqrt(3) noise for Gaussian noise (20 % for the sample size)
    assert np.allclose(doc["spread_m"], np.sqrt(3) * noise, rtol=0.2)


def test_capture_target_errors(tmp_path) -> None:
    from dloctl.commands.mocap import capture_target_main

    with pytest.raises(ConfigError, match="does not exist"):
        capture_target_main([str(tmp_path / "no" / "x.yaml")])
    with pytest.raises(ConfigError, match="takes key=value overrides"):
        capture_target_main([str(tmp_path / "x.yaml"), "bogus"])
    with pytest.raises(HardwareError, match="server_address, command_port"):
        capture_target_main([str(tmp_path / "x.yaml"), f"perception.params.command_port={free_port()}", "perception.params.timeout_s=0.1"])
    assert not (tmp_path / "x.yaml").exists()


def test_mocap_serve_streams_and_stops(tmp_path) -> None:
    import subprocess
    import sys

    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dloctl.cli", "mocap", "serve", "--command-port", str(port), "--duration", "30",
                             "--object", "steel_cable", "--ghosts", "1", "--version", "3.0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"NatNet 3.0 on 127.0.0.1:{port}" in line and "steel_cable (4 markers" in line
        from dloctl.natnet.client import NatNetClient

        c = NatNetClient("127.0.0.1", port, "127.0.0.1")
        try:
            c.connect()
            assert wait_for(lambda: c.stats().frames >= 5)
            rec = c.newest()
            assert rec is not None and len(rec.frame.labeled_markers) == 5  # 4 markers and a ghost
        finally:
            c.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_mocap_serve_bad_options() -> None:
    from dloctl.commands.mocap import mocap_main

    with pytest.raises(ConfigError, match=r"--version: NatNet version 2\.5 is not supported"):
        mocap_main(["serve", "--version", "2.5"])
    with pytest.raises(ConfigError, match="unknown subcommand 'play'"):
        mocap_main(["play"])
    with pytest.raises(ConfigError, match="rate must be in"):
        mocap_main(["serve", "--rate", "0", "--command-port", "0"])
    with pytest.raises(ConfigError, match="invalid float value"):
        mocap_main(["serve", "--rate", "fast"])
    with pytest.raises(ConfigError, match="trace.jsonl"):
        mocap_main(["serve", "--run", "/nonexistent/run"])


def test_a_calibration_file_gives_the_mocap_to_world_transform(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """perception.params.calibration_file: the file's world_T_mocap (what `dloctl calibrate` used)
    replaces rotation and translation_m; a file without it, or with an improper rotation, is refused."""
    import yaml

    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    doc = {"schema": "dloctl.calibration/1", "world_T_mocap": {"rotation": R.ravel().tolist(), "translation_m": [0.1, -0.2, 0.3]}, "arms": []}
    path = tmp_path / "cal.yaml"
    path.write_text(yaml.safe_dump(doc))
    p = build(None, calibration_file=str(path))
    np.testing.assert_array_equal(p.R, R)
    np.testing.assert_array_equal(p.t, [0.1, -0.2, 0.3])
    path.write_text(yaml.safe_dump({**doc, "world_T_mocap": {"rotation": (-R).ravel().tolist(), "translation_m": [0, 0, 0]}}))
    with pytest.raises(ConfigError, match="calibration_file's world_T_mocap.rotation .* reflection"):
        build(None, calibration_file=str(path))
    path.write_text(yaml.safe_dump({"schema": "dloctl.calibration/1", "arms": []}))
    with pytest.raises(ConfigError, match="has no world_T_mocap"):
        build(None, calibration_file=str(path))


def test_answers_from_another_address_than_server_address_are_refused_and_counted() -> None:
    """A Motive that answers from another address than the configured one (here: an emulator on every
    loopback address, asked at 127.0.0.5, answers from 127.0.0.1) never becomes the stream: open() fails,
    naming the ignored datagrams and where they came from, and the perception keeps the count."""
    with MotiveEmulator(lambda: cable(), host="0.0.0.0") as emu:
        perception = build(emu, server_address="127.0.0.5", timeout_s=0.2)
        with pytest.raises(HardwareError, match=r"datagrams from other addresses were ignored, the last from 127\.0\.0\.1:"):
            perception.open()
        assert perception.foreign_datagrams >= 1
    with MotiveEmulator(lambda: cable()) as emu:  # the same emulator at its own address: no foreign datagram
        perception = build(emu)
        try:
            perception.open()
            assert perception.foreign_datagrams == 0
        finally:
            perception.close()


POSE_ROBOT = '''
"""A robot that only reports two fixed gripper poses (world frame, s = 0 first); it refuses to move."""

from dataclasses import dataclass

import numpy as np

from dloctl.contracts import Pose
from dloctl.errors import HardwareError
from dloctl.rod.so3 import exp_so3


@dataclass
class Config:
    lift: float = 0.3


class PoseRobot:
    Config = Config

    def __init__(self, config, context):
        self.config, self.opened, self.closed = config, False, False

    def open(self):
        self.opened = True

    def grippers(self):
        if not self.opened:
            raise HardwareError("posebot: not open")
        return [Pose(np.array([0.0, 0.0, self.config.lift]), exp_so3(np.array([0.0, 1.5, 0.0]))),
                Pose(np.array([0.6, 0.05, self.config.lift]), exp_so3(np.array([0.1, 1.6, 0.2])))]

    def command(self, twists, dt_s):
        raise HardwareError("posebot: capture-target must not move the arms")

    def hold(self):
        pass

    def stop(self):
        pass

    def wrenches(self):
        return None

    def close(self):
        self.closed = True
'''


def test_capture_target_with_a_robot_records_the_grippers_poses(tmp_path) -> None:
    """`dloctl capture-target OUT robot=NAME ...` as a user types it: the markers from the Motive emulator
    and the grippers' poses read once from the robot (nothing commanded: this robot raises on command),
    written so that read_target gives them back; without robot= the line says the file is markers-only."""
    import os
    import subprocess
    import sys

    from loop_helpers import plugin_site

    from dloctl.rod.so3 import exp_so3
    from dloctl.targets import read_target

    env = plugin_site(tmp_path, "posebot_pkg", POSE_ROBOT, "posebot = posebot_pkg:PoseRobot", dict(os.environ))
    shape = np.column_stack([STEEL_S * 0.97, 0.01 * STEEL_S, 0.3 + 0.0 * STEEL_S])
    with MotiveEmulator(lambda: shape, version=(4, 1), rate_hz=240) as emu:
        args = ["object=steel_cable", f"perception.params.command_port={emu.command_port}", "perception.params.start_point=[0.0,0.0,0.3]",
                "--duration", "0.3"]
        out = tmp_path / "taught.json"
        res = subprocess.run([sys.executable, "-m", "dloctl.cli", "capture-target", str(out), *args, "robot=posebot", "robot.params.lift=0.31"],
                             capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
        plain = subprocess.run([sys.executable, "-m", "dloctl.cli", "capture-target", str(tmp_path / "plain.json"), *args],
                               capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "2 grippers' poses from robot=posebot" in res.stdout
    tf = read_target(str(out), "steel_cable", STEEL_S, arms=2)
    assert tf.grippers is not None and len(tf.grippers) == 2
    assert np.allclose(tf.grippers[1].p, [0.6, 0.05, 0.31]) and np.allclose(tf.grippers[1].R, exp_so3(np.array([0.1, 1.6, 0.2])))
    assert np.abs(tf.points - shape).max() < 1e-6
    assert plain.returncode == 0, plain.stderr
    assert "markers only" in plain.stdout and read_target(str(tmp_path / "plain.json"), "steel_cable", STEEL_S).grippers is None
