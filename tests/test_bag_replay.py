"""Replay: ``perception=replay`` from mocap4ros2 bags, per-marker point topics, our bags and run
directories, on the loop's clock, ending at the end of the data; ``robot=replay``; ``dloctl replay``
reproducing a recorded simulated run bit for bit."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_tui_support import recorded

from dloctl.bag.reader import EndOfRecording, marker_frames
from dloctl.bag.writer import write_recording
from dloctl.contracts import PluginContext, Pose
from dloctl.errors import ConfigError, HardwareError
from dloctl.loop.records import from_row

MOCAP_MSGS = Path(__file__).parent / "data" / "mocap4r2_msgs"  # definitions from mocap4ros2 (see its README.md)
EPOCH_NS = 1_700_000_000_000_000_000


def _rows() -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    setup, rows, summary = recorded()
    return setup, [{**r, "iteration": i} for i, r in enumerate(rows)], summary


def _context(n_markers: int, arms: int = 2) -> PluginContext:
    from dloctl.config import ObjectConfig, build_model

    base = Pose(np.zeros(3), np.eye(3)) if arms == 1 else None
    return PluginContext(model=build_model(ObjectConfig()), marker_s=np.linspace(0.1, 0.4, n_markers), arms=arms,
                         rng=np.random.default_rng(0), base_pose=base)


def _mocap_store() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name in ("Marker", "Markers"):
        types.update(get_types_from_msg((MOCAP_MSGS / f"{name}.msg").read_text(encoding="utf-8"), f"mocap4r2_msgs/msg/{name}"))
    store.register(types)
    return store


def _write_mocap_bag(path: Path, times_s: np.ndarray, frames_m: np.ndarray, ids: list[int], topic: str = "/markers") -> None:
    """A bag as a mocap4ros2 driver records it: Markers in mm, our markers under ``ids`` in shuffled
    order, plus a stray marker (index 99) the replay must ignore."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _mocap_store()
    T = store.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(topic, "mocap4r2_msgs/msg/Markers", typestore=store)
        for k, (t, pts) in enumerate(zip(times_s, frames_m, strict=True)):
            ns = EPOCH_NS + round(t * 1e9)
            header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), "mocap")
            markers = [T["mocap4r2_msgs/msg/Marker"](1, 99, "stray", T["geometry_msgs/msg/Point"](9.0, 9.0, 9.0))]
            for j in reversed(range(len(ids))):
                p = pts[j] * 1e3
                markers.append(T["mocap4r2_msgs/msg/Marker"](1, ids[j], f"m{ids[j]}", T["geometry_msgs/msg/Point"](*map(float, p))))
            w.write(conn, ns, store.serialize_cdr(T["mocap4r2_msgs/msg/Markers"](header, k, markers), "mocap4r2_msgs/msg/Markers"))


def test_a_mocap4ros2_bag_replays_into_the_trials_frames(tmp_path: Path) -> None:
    from dloctl_plugins.perception.replay import ReplayPerception, ReplayPerceptionConfig

    _setup, rows, _ = _rows()
    frames = np.array([r["markers"] for r in rows], dtype=float)
    times = np.arange(len(rows)) / 120.0  # a 120 Hz camera
    ids = [7, 3, 12, 5][: frames.shape[1]]
    _write_mocap_bag(tmp_path / "mocap", times, frames, ids)
    got = marker_frames(tmp_path / "mocap", frames.shape[1], "mocap4r2", marker_ids=ids, scale=1e-3)
    assert np.allclose(got.times_s, times, atol=1e-9)
    assert np.allclose(got.markers, frames, atol=1e-12)  # m -> mm -> m: round-off only
    cfg = ReplayPerceptionConfig(source=str(tmp_path / "mocap"), format="mocap4r2", marker_ids=ids, scale=1e-3)
    perception = ReplayPerception(cfg, _context(frames.shape[1]))
    perception.open()
    dt = 0.01  # the loop at 100 Hz samples the newest frame at or before its time
    for k in range(0, 40):
        frame = perception.read(k * dt)
        j = int(np.floor(k * dt * 120.0 + 1e-6))
        assert frame.seq == j + 1 and np.allclose(frame.markers, frames[j], atol=1e-12)
        assert frame.stamp_s == pytest.approx(times[j])
    with pytest.raises(EndOfRecording, match="end of recording"):
        perception.read(times[-1] + 0.1)


def test_per_marker_point_topics_replay_with_a_topic_map(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    from dloctl.bag.types import typestore

    store = typestore()
    T = store.types
    pts = np.random.default_rng(1).normal(size=(20, 2, 3))
    with Writer(tmp_path / "vrpn", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        a = w.add_connection("/vrpn/m0/point", "geometry_msgs/msg/PointStamped", typestore=store)
        b = w.add_connection("/vrpn/m1/pose", "geometry_msgs/msg/PoseStamped", typestore=store)
        for k in range(20):
            ns = EPOCH_NS + k * 10_000_000
            h = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), "world")
            point = T["geometry_msgs/msg/PointStamped"](h, T["geometry_msgs/msg/Point"](*pts[k, 0]))
            w.write(a, ns, store.serialize_cdr(point, "geometry_msgs/msg/PointStamped"))
            pose = T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](*pts[k, 1]), T["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0))
            w.write(b, ns + 1000, store.serialize_cdr(T["geometry_msgs/msg/PoseStamped"](h, pose), "geometry_msgs/msg/PoseStamped"))
    got = marker_frames(tmp_path / "vrpn", 2, "points", topic_map=["/vrpn/m0/point", "/vrpn/m1/pose"])
    # a frame per message of the first topic; the second's newest at or before it (1 us later: the previous one)
    assert np.array_equal(got.markers[:, 0], pts[:, 0])
    assert np.isnan(got.markers[0, 1]).all() and np.array_equal(got.markers[1:, 1], pts[:-1, 1])


def test_our_bag_and_run_directory_replay_cycle_by_cycle(tmp_path: Path) -> None:
    from dloctl_plugins.perception.replay import ReplayPerception, ReplayPerceptionConfig
    from dloctl_plugins.robots.replay import ReplayRobot, ReplayRobotConfig

    from dloctl.bag.reader import as_run_dir, load_rows
    from dloctl.rod.so3 import exp_so3

    setup, rows, summary = _rows()
    write_recording(tmp_path / "bag", "mcap", "seed: 0\n", setup, rows, summary, EPOCH_NS)
    run_dir = as_run_dir(load_rows(tmp_path / "bag"), tmp_path / "run")
    n = len(rows[0]["markers"])
    for source in (tmp_path / "bag", run_dir):
        perception = ReplayPerception(ReplayPerceptionConfig(source=str(source)), _context(n))
        robot = ReplayRobot(ReplayRobotConfig(source=str(source)), _context(n))
        perception.open()
        robot.open()
        assert perception.read(0.0).seq == perception.read(0.0).seq  # the set-up's read and cycle 0 share a frame
        for k, row in enumerate(rows):
            now = 0.01 * k  # any loop clock: a later time is the next cycle
            frame = perception.read(now)
            assert np.array_equal(frame.markers, np.array(row["markers"], dtype=float), equal_nan=True)
            assert frame.seq == row.get("frame_seq", k + 1) and frame.stamp_s == pytest.approx(now - row.get("frame_age_s", 0.0))
            g = robot.grippers()
            assert np.array_equal(g[1].p, row["grippers"][1][:3]) and np.array_equal(g[1].R, exp_so3(np.array(row["grippers"][1][3:])))
            assert np.array_equal(robot.world.markers(), frame.markers, equal_nan=True)
            robot.command(np.full((2, 6), float(k)), 0.01)
            w = robot.wrenches()
            assert (w is None) == (not row.get("wrenches"))
        assert [float(c[0, 0]) for c in robot.commanded] == [float(k) for k in range(len(rows))]
        with pytest.raises(EndOfRecording):
            perception.read(1e6)
        with pytest.raises(HardwareError, match="end of recording"):
            robot.grippers()


def test_the_frame_before_the_loop_is_served_once_before_the_recorded_cycles(tmp_path: Path) -> None:
    """perception.params.pre_loop_markers (what `dloctl replay` sets from setup.json's initial_markers when
    the recorded t = 0 search ran before the loop): the first read returns it, then cycle 0, 1, ... as
    without it; a list that is not x y z per marker is refused naming the key."""
    from dloctl_plugins.perception.replay import ReplayPerception, ReplayPerceptionConfig

    from dloctl.bag.reader import as_run_dir, load_rows

    setup, rows, summary = _rows()
    write_recording(tmp_path / "bag", "mcap", "seed: 0\n", setup, rows, summary, EPOCH_NS)
    run_dir = as_run_dir(load_rows(tmp_path / "bag"), tmp_path / "run")
    n = len(rows[0]["markers"])
    pre = np.arange(3.0 * n) * 1e-3
    perception = ReplayPerception(ReplayPerceptionConfig(source=str(run_dir), pre_loop_markers=pre.tolist()), _context(n))
    perception.open()
    assert np.array_equal(perception.read(0.0).markers, pre.reshape(n, 3))
    for k, row in enumerate(rows[:3]):
        assert np.array_equal(perception.read(0.01 * k).markers, np.array(row["markers"], dtype=float), equal_nan=True)
    with pytest.raises(ConfigError, match="pre_loop_markers has 2 numbers"):
        ReplayPerception(ReplayPerceptionConfig(source=str(run_dir), pre_loop_markers=[0.0, 1.0]), _context(n))


def test_the_replay_robot_refuses_what_a_recording_cannot_do(tmp_path: Path) -> None:
    from dloctl_plugins.robots.replay import ReplayRobot, ReplayRobotConfig

    from dloctl.errors import ConfigError

    setup, rows, summary = _rows()
    write_recording(tmp_path / "bag", "mcap", "seed: 0\n", setup, rows, summary, EPOCH_NS)
    n = len(rows[0]["markers"])
    one_arm = ReplayRobot(ReplayRobotConfig(source=str(tmp_path / "bag")), _context(n, arms=1))
    with pytest.raises(ConfigError, match="recorded with 2 arms, the task has 1"):
        one_arm.open()
    robot = ReplayRobot(ReplayRobotConfig(source=str(tmp_path / "bag")), _context(n))
    robot.open()
    with pytest.raises(ConfigError, match="task.initial=current"):
        robot.place(robot.grippers())
    with pytest.raises(ConfigError, match="no model of the object"):
        robot.world.equilibrium(*robot.grippers())


def test_replay_refuses_overrides_it_sets_itself(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dloctl.cli import main

    setup, rows, summary = _rows()
    write_recording(tmp_path / "bag", "mcap", "seed: 0\n", setup, rows, summary, EPOCH_NS)
    assert main(["replay", str(tmp_path / "bag"), "perception=sim"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "perception is set by the replay" in err
    assert main(["replay", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such bag or run directory" in err


@pytest.mark.slow
def test_replay_reproduces_a_recorded_simulated_run_bit_for_bit(tmp_path: Path) -> None:
    """A short sim run recorded with the bag sink (with the grippers' exact rotation matrices added to
    each record, as the loop would record them: see docs/bags.md), replayed with its own config."""
    from omegaconf import OmegaConf

    from dloctl.bag.sink import BagSink
    from dloctl.commands.bag import replay_main
    from dloctl.config import compose_config
    from dloctl.loop.records import to_row
    from dloctl.loop.runner import build_trial
    from dloctl.loop.sinks import RunWriter

    cfg, rc = compose_config(["task.max_iterations=40", "object=rubber_band", "seed=3"])
    run = tmp_path / "run"
    rc.run_dir = str(run)
    seen: list[list[np.ndarray]] = []

    class ExactRotations(BagSink):
        def on_iteration(self, record: Any) -> None:
            row = to_row(record)
            row["gripper_rotations"] = [R.reshape(-1).tolist() for R in seen[-1]]
            super().on_iteration(row)

    bag = ExactRotations(run / "rosbag", "mcap", OmegaConf.to_yaml(cfg, resolve=True))
    trial = build_trial(rc, [RunWriter(run), bag])
    robot = trial.plugins.robot
    real = robot.grippers

    def grippers() -> list[Pose]:
        g = real()
        seen.append([p.R.copy() for p in g])
        return g

    robot.grippers = grippers
    summary = trial.run()
    assert summary.iterations == 40
    import gc

    frozen = gc.get_freeze_count()
    assert replay_main([str(run / "rosbag"), f"hydra.run.dir={tmp_path / 'replay'}", "ui=none"]) == 0
    assert gc.get_freeze_count() <= frozen  # what the reading froze is handed back to the collector
    total = json.loads((tmp_path / "replay" / "replay.json").read_text())
    assert total["cycles_replayed"] == total["identical_cycles"] == 40
    recorded_rows = [json.loads(line) for line in (run / "trace.jsonl").read_text().splitlines()]
    replayed = [json.loads(line) for line in (tmp_path / "replay" / "trace.jsonl").read_text().splitlines()]
    for a, b in zip(recorded_rows, replayed, strict=True):
        assert (a["gamma_hat"], a["gamma_next"], a["commands"], a["markers"]) == (b["gamma_hat"], b["gamma_next"], b["commands"], b["markers"])
    per_cycle = [json.loads(line) for line in (tmp_path / "replay" / "replay.jsonl").read_text().splitlines()]
    assert all(r["command_diff_max"] == 0.0 for r in per_cycle)
    # another estimator on the same recording: evaluated at every cycle, differing twists reported
    assert replay_main([str(run / "rosbag"), f"hydra.run.dir={tmp_path / 'kin'}", "ui=none", "estimator=kinematic"]) == 0
    other = json.loads((tmp_path / "kin" / "replay.json").read_text())
    assert other["cycles_replayed"] == 40 and other["identical_cycles"] < 40 and other["command_diff_max"] > 0
    # the replay compares the records it kept in memory: the same per-cycle rows and totals as comparing
    # the trace it wrote, read back from disk (NaN as null, floats round-tripped)
    from dloctl.bag.reader import load_rows
    from dloctl.commands.bag import _finite_json, compare
    from dloctl.loop.records import from_row, read_trace
    from dloctl.loop.runfiles import trace_records

    recorded = [from_row(row, partial=True) for row in load_rows(run / "rosbag").rows]
    for name, written in (("replay", total), ("kin", other)):
        from_disk, disk_total = compare(recorded, trace_records(read_trace(str(tmp_path / name / "trace.jsonl"))))
        assert json.loads(json.dumps(_finite_json(disk_total))) == {k: v for k, v in written.items() if k != "source"}
        kept = [json.loads(line) for line in (tmp_path / name / "replay.jsonl").read_text().splitlines()]
        assert kept == json.loads(json.dumps(_finite_json(from_disk))), name


def _per_row_reference(rec: dict[str, Any], rep: dict[str, Any], key: str) -> float:
    """The comparison's definition for one cycle, written out independently: largest |replayed - recorded|
    of equally shaped values, NaN (null) against NaN 0, NaN against a number (or inf against inf) inf,
    different shapes inf."""
    a = np.asarray(rec.get(key) or [], dtype=float)
    b = np.asarray(rep.get(key) or [], dtype=float)
    if a.shape != b.shape:
        return float("inf")
    worst = 0.0
    for x, y in zip(a.ravel().tolist(), b.ravel().tolist(), strict=True):
        both_nan = x != x and y != y
        d = 0.0 if both_nan else abs(x - y)
        worst = max(worst, float("inf") if d != d else d)
    return worst


@pytest.mark.parametrize("ragged", [False, True])
def test_compare_per_cycle_differences_follow_their_definition(ragged: bool) -> None:
    """``compare`` works on all cycles at once when their values stack and cycle by cycle when they do
    not (a cycle without commands): both give the per-cycle definition exactly, nulls and infinities
    included, and the replayed - recorded twists."""
    from dloctl.commands.bag import compare

    rng = np.random.default_rng(5)
    recorded, replayed = [], []
    for i in range(12):
        rec = {"iteration": i, "commands": rng.normal(size=(2, 6)).tolist(), "gamma_hat": rng.normal(size=12).tolist(),
               "gamma_next": rng.normal(size=12).tolist(), "cosine": 0.5}
        rep = json.loads(json.dumps(rec))
        if i % 3 == 1:
            rep["commands"][1][2] += 1e-7 * i
        if i % 4 == 2:
            rec["gamma_hat"][3] = rep["gamma_hat"][3] = None  # NaN both sides: no difference
            rep["gamma_next"][0] = None  # NaN on one side: infinitely apart
        if i == 7:
            rec["gamma_next"][5], rep["gamma_next"][5] = float("inf"), float("inf")  # inf - inf: not identical
        recorded.append(rec)
        replayed.append(rep)
    if ragged:
        replayed[3]["commands"] = []
    per_cycle, total = compare([from_row(r, partial=True) for r in recorded], [from_row(r, partial=True) for r in replayed])
    for rec, rep, row in zip(recorded, replayed, per_cycle, strict=True):
        for key, column in (("commands", "command_diff_max"), ("gamma_hat", "gamma_hat_diff_max"), ("gamma_next", "gamma_next_diff_max")):
            assert row[column] == _per_row_reference(rec, rep, key)
        same_shape = np.shape(rec["commands"]) == np.shape(rep["commands"] or [])
        expected = (np.asarray(rep["commands"]) - np.asarray(rec["commands"])).tolist() if same_shape else []
        assert row["command_diff"] == expected
    assert per_cycle[3]["command_diff_max"] == (float("inf") if ragged else 0.0)
    assert per_cycle[7]["gamma_next_diff_max"] == float("inf") and per_cycle[2]["gamma_next_diff_max"] == float("inf")
    assert per_cycle[1]["command_diff_max"] == pytest.approx(1e-7, rel=1e-6)  # 1e-7 added to a number of order 1
    assert total["cycles_replayed"] == 12 and total["command_diff_max"] == max(r["command_diff_max"] for r in per_cycle)


def test_the_kept_records_read_as_the_trace_reads_back() -> None:
    """The replay's in-memory comparison turns what the run writer writes as null (NaN, ±inf, in nested
    lists too) into None, as reading the trace back does; finite values are kept as they are; a freeze
    of an in-process caller's own survives a replay (only the replay's own is undone)."""
    import gc
    import math

    from dloctl.commands.bag import ReplayedRecords, replay_main
    from dloctl.loop.records import from_row

    nan, inf = float("nan"), float("inf")
    kept = ReplayedRecords()
    kept.on_iteration(from_row({"iteration": 3, "cosine": nan, "gamma_hat": [1.5, nan, -inf], "gamma_next": [],
                                "commands": [[inf, 0.0, -2.0], [nan, 1.0, 3.0]]}, partial=True))
    (r,) = kept.as_read()
    assert (r.iteration, r.gamma_hat, r.gamma_next, r.commands) == (3, [1.5, None, None], [], [[None, 0.0, -2.0], [None, 1.0, 3.0]])
    assert math.isnan(r.cosine)  # a float field: null reads back as NaN
    gc.freeze()
    try:
        before = gc.get_freeze_count()
        assert before > 0 and replay_main(["/nonexistent/recording"]) != 0
        assert gc.get_freeze_count() > 0.9 * before  # still frozen (objects freed by their reference counts leave it)
    finally:
        gc.unfreeze()
