"""Bags round trip: every topic written, read back with rosbags and compared; the MCAP file also read by
an independent reader (the ``mcap`` package) to the same messages and stamps; sqlite3 and ROS 1 too."""

from __future__ import annotations

import collections
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_tui_support import recorded

from dloctl.bag import topics as T
from dloctl.bag.reader import as_run_dir, load_rows, read_messages
from dloctl.bag.types import OWN_TYPES, msg_definitions, msgtype, typestore
from dloctl.bag.writer import BagWriter, write_recording
from dloctl.rod.so3 import exp_so3

EPOCH_NS = 1_700_000_000_123_456_789
CONFIG = "object:\n  name: rubber_band\nseed: 3\n"


def _write(tmp_path: Path, storage: str = "mcap", rows: list[dict[str, Any]] | None = None) -> tuple[Path, dict, list, dict]:
    setup, all_rows, summary = recorded()
    # the recorded trace keeps every third iteration; a recording's iterations are 0, 1, 2, ...
    rows = [{**r, "iteration": i} for i, r in enumerate(all_rows if rows is None else rows)]
    path = tmp_path / ("rec.bag" if storage == "rosbag1" else "rec")
    write_recording(path, storage, CONFIG, setup, rows, summary, EPOCH_NS)
    return path, setup, rows, summary


def _nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def _same(a: Any, b: Any) -> bool:
    return bool(np.array_equal(np.asarray([_nan(x) for x in a], float), np.asarray([_nan(x) for x in b], float), equal_nan=True))


def test_own_message_types_are_shipped_and_registered() -> None:
    defs = msg_definitions()
    assert sorted(defs) == sorted(msgtype(n) for n in OWN_TYPES)
    store = typestore()
    for name in defs:
        assert name in store.types
    g = store.types[msgtype("Gamma0")]
    assert [f for f in g.__dataclass_fields__ if not f.startswith("_")] == ["header", "iteration", "p0", "rotvec_r0", "n0", "m0"]


def test_every_topic_round_trips_through_rosbags(tmp_path: Path) -> None:
    path, setup, rows, summary = _write(tmp_path)
    by_topic: dict[str, list[tuple[int, Any]]] = collections.defaultdict(list)
    for topic, _type, ns, msg in read_messages(path):
        by_topic[topic].append((ns, msg))
    n = len(rows)
    arms = len(rows[0]["grippers"])
    assert by_topic[T.T_CONFIG][0][1].data == CONFIG
    assert json.loads(by_topic[T.T_SETUP][0][1].data) == setup
    assert json.loads(by_topic[T.T_SUMMARY][0][1].data) == summary
    target = by_topic[T.T_TARGET][0][1].poses
    assert [[p.position.x, p.position.y, p.position.z] for p in target] == setup["target"]
    assert [json.loads(m.row_json) for _, m in by_topic[T.T_RECORD]] == rows
    # stamps: the recording's epoch + the loop's time, on every per-cycle topic and in the headers
    stamps = [T.stamp_ns(EPOCH_NS, r["time_s"]) for r in rows]
    for topic in (T.T_RECORD, T.T_TF, T.T_MARKERS, T.T_ERRORS, T.T_STABILITY, T.T_TIMING, T.gripper_topic(0, "pose")):
        assert [ns for ns, _ in by_topic[topic]] == stamps, topic
        h = by_topic[topic][-1][1].header if topic != T.T_TF else by_topic[topic][-1][1].transforms[0].header
        assert h.stamp.sec * 10**9 + h.stamp.nanosec == stamps[-1] and h.frame_id == "world"
    for i in range(arms):
        poses = by_topic[T.gripper_topic(i, "pose")]
        twists = by_topic[T.gripper_topic(i, "twist_cmd")]
        assert len(poses) == len(twists) == n
        for (_, pose), (_, tw), (_, tf), row in zip(poses, twists, by_topic[T.T_TF], rows, strict=True):
            g = row["grippers"][i]
            q = pose.pose.orientation
            # the quaternion is the recorded rotation vector's rotation (to round-off of the conversion)
            R = exp_so3(np.array(g[3:6]))
            Rq = _quat_matrix(q.x, q.y, q.z, q.w)
            assert np.allclose(R, Rq, atol=1e-12)
            assert [pose.pose.position.x, pose.pose.position.y, pose.pose.position.z] == g[:3]
            c = row["commands"][i]
            assert _same([tw.twist.linear.x, tw.twist.linear.y, tw.twist.linear.z, tw.twist.angular.x, tw.twist.angular.y, tw.twist.angular.z], c)
            assert tf.transforms[i].child_frame_id == f"gripper_{i}" and tf.transforms[i].transform.translation.x == g[0]
        targets = by_topic[T.gripper_topic(i, "target")]
        assert len(targets) == sum(1 for r in rows if r["targets"])
        wrenches = by_topic[T.gripper_topic(i, "wrench")]
        assert len(wrenches) == sum(1 for r in rows if r.get("wrenches"))
    for (_, gh), row in zip(by_topic[T.T_GAMMA_HAT], [r for r in rows if len(r["gamma_hat"]) == 12], strict=True):
        assert _same([*gh.p0, *gh.rotvec_r0, *gh.n0, *gh.m0], row["gamma_hat"]) and gh.iteration == row["iteration"]
    assert len(by_topic[T.T_GAMMA_NEXT]) == sum(1 for r in rows if len(r["gamma_next"]) == 12)
    for (_, e), (_, s), (_, t), (_, m), row in zip(by_topic[T.T_ERRORS], by_topic[T.T_STABILITY], by_topic[T.T_TIMING],
                                                  by_topic[T.T_MARKERS], rows, strict=True):
        assert _same(e.errors_mm, row["errors_mm"]) and _same([e.mean_error_mm], [row["mean_error_mm"]])
        assert _same([s.sigma_min, s.fold_margin, s.cosine, s.gain], [row["sigma_min"], row.get("fold_margin"), row["cosine"], row["gain"]])
        assert s.held == row["held"] and s.supervisor == row.get("supervisor", "")
        assert list(t.phases) == list(row["timing_ms"]) and _same(t.ms, row["timing_ms"].values())
        assert _same([c for p in m.poses for c in (p.position.x, p.position.y, p.position.z)], [c for p in row["markers"] for c in p])
    events = [(m.iteration, m.text) for _, m in by_topic[T.T_EVENTS]]
    assert events == [(r["iteration"], r["event"]) for r in rows if r["event"]]
    shapes = by_topic[T.T_SHAPES]
    assert 0 < len(shapes) <= n and [m.ns for m in shapes[0][1].markers] == ["measured", "model", "target"]
    assert [[p.x, p.y, p.z] for p in shapes[0][1].markers[2].points] == setup["target"]


def _quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_the_mcap_package_reads_the_same_messages_and_stamps(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path, *_ = _write(tmp_path)
    ours = sorted((topic, ns) for topic, _t, ns, _m in read_messages(path))
    with open(next(path.glob("*.mcap")), "rb") as fh:
        reader = make_reader(fh)
        theirs = sorted((channel.topic, message.log_time) for _s, channel, message in reader.iter_messages())
        summary = reader.get_summary()
    assert theirs == ours
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == len(ours)
    schemas = {s.name for s in summary.schemas.values()}
    assert msgtype("Record") in schemas and "visualization_msgs/msg/MarkerArray" in schemas


@pytest.mark.parametrize("storage", ["sqlite3", "rosbag1"])
def test_other_storages_round_trip(tmp_path: Path, storage: str) -> None:
    path, setup, rows, summary = _write(tmp_path, storage)
    rec = load_rows(path)
    assert (rec.config_yaml, rec.setup, rec.rows, rec.summary) == (CONFIG, setup, rows, summary)


def test_a_bag_becomes_the_run_directory_it_records(tmp_path: Path) -> None:
    from dloctl.loop.runfiles import check_trial_dir

    path, setup, rows, summary = _write(tmp_path)
    view = as_run_dir(load_rows(path), tmp_path / "view")
    check = check_trial_dir(view)
    assert not check.problems and check.rows == rows and check.summary is not None and check.summary.status == summary["status"]


def test_the_writer_refuses_to_overwrite(tmp_path: Path) -> None:
    from dloctl.bag.writer import BagWriteError

    (tmp_path / "rec").mkdir()
    with pytest.raises(BagWriteError, match=r"cannot create the bag .*rec: .*exists already"):
        BagWriter(tmp_path / "rec").open()


def test_the_cdr_encoder_writes_what_rosbags_writes() -> None:
    """Every per-cycle payload encoded by dloctl.bag.cdr, decoded and re-encoded by rosbags: the same bytes."""
    _setup, rows, _ = recorded()
    store = typestore()
    row = {**rows[40], "event": "gain 0.05 -> 0.06", "supervisor": "speed", "wrenches": [[0.1] * 6, [float("nan")] * 6]}
    seen = set()
    for _topic, typename, payload in T.cycle_messages(row, EPOCH_NS, [[0.0, 0.0, 0.0]], shapes=False):
        assert isinstance(payload, bytes)
        assert bytes(store.serialize_cdr(store.deserialize_cdr(payload, typename), typename)) == payload, typename
        seen.add(typename)
    assert len(seen) == 11


def test_records_from_the_loop_read_back_as_their_trace_rows(tmp_path: Path) -> None:
    """The sink writes the IterationRecord itself (NaN as NaN); read back it is exactly its trace.jsonl row."""
    from dloctl.bag.sink import BagSink
    from dloctl.loop.records import from_row, to_row

    setup, rows, summary = recorded()
    records = [from_row({**r, "iteration": i}) for i, r in enumerate(rows)]
    sink = BagSink(tmp_path / "rec", "mcap", CONFIG)
    sink.on_start(setup)
    for rec in records:
        sink.on_iteration(rec)
    sink.close()
    got = load_rows(tmp_path / "rec").rows
    assert got == [json.loads(json.dumps(to_row(r))) for r in records]


def _every_field_set(k: int) -> Any:
    """An IterationRecord with every field given a value of its type that is not the default (so a
    column the bag left out could not pass as its default); dict columns (``robot_status``,
    ``jacobian_status``, any added later) hold nested values, NaN included."""
    import dataclasses
    import typing

    from dloctl.loop.records import IterationRecord

    hints = typing.get_type_hints(IterationRecord)
    values: dict[str, Any] = {}
    for i, f in enumerate(dataclasses.fields(IterationRecord)):
        t, x = hints[f.name], 0.5 + i + k / 8  # exact in binary: compared bit for bit
        origin, args = typing.get_origin(t), typing.get_args(t)
        if t is bool:
            values[f.name] = True
        elif t is int:
            values[f.name] = i + k + 1
        elif t is float:
            values[f.name] = x
        elif t is str:
            values[f.name] = f"{f.name} {k}"
        elif origin is dict:
            values[f.name] = ({"phase_a": x, "phase_b": x + 1} if args[1] is float else
                              {"trust": x, "weights": [x, math.nan, 2.0], "nested": {"ok": True, "n": k, "why": "rls"}, "none": None})
        elif origin is list and args[0] is float:
            values[f.name] = [x + j for j in range(11)] + [math.nan]  # 12: a Γ0's length
        elif origin is list:
            values[f.name] = [[x + j for j in range(6)], [x + 6, math.nan, x + 8, x + 9, x + 10, x + 11]]  # 6: a pose's, a twist's
        else:
            raise AssertionError(f"IterationRecord.{f.name}: a field type {t} this test does not fill; extend it")
    values["iteration"] = k  # a recording's cycles are 0, 1, 2, ...
    return IterationRecord(**values)


def test_record_carries_every_trace_column_dict_columns_included(tmp_path: Path) -> None:
    """/dloctl/record read back is the trace.jsonl line of the same record, column for column, for every
    IterationRecord field (enumerated, so a field added later is covered), jacobian_status included."""
    import orjson

    from dloctl.bag.sink import BagSink
    from dloctl.loop.records import IterationRecord, row_json

    records = [_every_field_set(k) for k in range(3)]
    assert isinstance(records[0], IterationRecord) and records[0].jacobian_status["nested"]["why"] == "rls"
    sink = BagSink(tmp_path / "rec", "mcap", CONFIG)
    sink.on_start(recorded()[0])
    for rec in records:
        sink.on_iteration(rec)
    sink.close()
    assert sink._error is None
    got = load_rows(tmp_path / "rec").rows
    want = [orjson.loads(row_json(r)) for r in records]
    assert [sorted(g) for g in got] == [sorted(w) for w in want]
    for g, w in zip(got, want, strict=True):
        for key in w:
            assert g[key] == w[key], key
