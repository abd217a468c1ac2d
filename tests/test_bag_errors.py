"""Malformed, truncated and foreign bags, and missing topics: one line naming the topic or the file,
never a traceback; a cut-short MCAP keeps its complete chunks and is recovered into a bag that opens."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from test_tui_support import recorded

from dloctl.bag.reader import BagReadError, load_rows, marker_frames, read_messages, recover
from dloctl.bag.sink import BagSink
from dloctl.bag.writer import write_recording
from dloctl.cli import main

EPOCH_NS = 1_700_000_000_000_000_000


def _rows() -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    setup, rows, summary = recorded()
    return setup, [{**r, "iteration": i} for i, r in enumerate(rows)], summary


def _one_line(capsys: pytest.CaptureFixture[str], *needles: str) -> None:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dloctl: error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err


def test_malformed_files_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x05" + (10**12).to_bytes(8, "little") + b"xx")  # a record longer than the file
    with pytest.raises(BagReadError, match=r"junk.mcap is truncated \(cut at byte 19, within its header\)"):
        load_rows(junk)
    not_a_bag = tmp_path / "notes.txt"
    not_a_bag.write_text("hello")
    assert main(["replay", str(not_a_bag)]) == 2
    _one_line(capsys, "notes.txt", "neither a bag")
    bad_dir = tmp_path / "badbag"
    bad_dir.mkdir()
    (bad_dir / "metadata.yaml").write_text("rosbag2_bagfile_information: [not, a, mapping\n")
    assert main(["monitor", str(bad_dir)]) == 2
    _one_line(capsys, "badbag")
    assert main(["export", str(bad_dir)]) == 2
    _one_line(capsys, "badbag", "not a run directory")


def test_a_foreign_bag_and_missing_topics_name_the_topic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import numpy as np
    from test_bag_replay import _write_mocap_bag

    _write_mocap_bag(tmp_path / "mocap", np.arange(3) / 100.0, np.zeros((3, 2, 3)), [1, 2])
    assert main(["replay", str(tmp_path / "mocap")]) == 2
    _one_line(capsys, "topic /dloctl/setup is missing", "not a dloctl recording")
    with pytest.raises(BagReadError, match=r"topic /mocap/markers is missing or empty"):
        marker_frames(tmp_path / "mocap", 2, "mocap4r2", topic="/mocap/markers")
    with pytest.raises(BagReadError, match=r"topic /markers carries mocap4r2_msgs/msg/Markers, not PointStamped"):
        marker_frames(tmp_path / "mocap", 1, "points", topic_map=["/markers"])
    with pytest.raises(BagReadError, match=r"topic_map has 1 topics for 2 markers"):
        marker_frames(tmp_path / "mocap", 2, "points", topic_map=["/markers"])
    setup, rows, summary = _rows()
    write_recording(tmp_path / "ours", "mcap", "", setup, rows, summary, EPOCH_NS)
    with pytest.raises(BagReadError, match=r"recorded markers have shape \(\d, 3\), the object has 7 markers"):
        marker_frames(tmp_path / "ours", 7)
    assert main(["replay", str(tmp_path / "ours")]) == 2
    _one_line(capsys, "carries no config", "/dloctl/config")


def test_a_cut_short_mcap_keeps_its_complete_chunks_and_is_recovered(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from dloctl.bag.types import typestore

    setup, rows, summary = _rows()
    bag = tmp_path / "rec"
    sink = BagSink(bag, "mcap", "seed: 0\n", flush_period_s=0.0)  # a chunk per record: the finest recovery
    sink.on_start(setup)
    for row in rows:
        sink.on_iteration(row)
    sink.close()
    mcap_file = next(bag.glob("*.mcap"))
    data = mcap_file.read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "cut.mcap").write_bytes(data[: len(data) // 2])  # killed half way: no summary, no metadata.yaml
    got = load_rows(cut)
    assert 0 < len(got.rows) < len(rows) and got.rows == rows[: len(got.rows)]
    assert got.setup == setup and got.summary is None and got.config_yaml == "seed: 0\n"
    # with metadata.yaml present (copied from the complete bag) the scan reads it too
    (cut / "metadata.yaml").write_text((bag / "metadata.yaml").read_text().replace("rec.mcap", "cut.mcap"))
    assert load_rows(cut).rows == got.rows
    (cut / "metadata.yaml").unlink()
    fixed = recover(cut)
    with AnyReader([fixed], default_typestore=typestore()) as reader:
        n_rosbags = sum(1 for _ in reader.messages())
    with open(next(fixed.glob("*.mcap")), "rb") as fh:
        n_mcap = sum(1 for _ in make_reader(fh).iter_messages())
    assert n_rosbags == n_mcap == sum(1 for _ in read_messages(cut)) and load_rows(fixed).rows == got.rows
    with pytest.raises(BagReadError, match="nothing to recover"):
        recover(bag)


def test_export_refuses_a_corrupt_run_and_an_existing_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    setup, rows, summary = _rows()
    run = tmp_path / "run"
    run.mkdir()
    (run / "setup.json").write_text(json.dumps(setup))
    (run / "trace.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "summary.json").write_text(json.dumps(summary))
    assert main(["export", str(run)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert main(["export", str(run)]) == 2
    _one_line(capsys, "rosbag exists already")
    assert main(["export", str(run), "--storage", "zip"]) == 2
    _one_line(capsys, "--storage must be one of mcap, sqlite3, rosbag1")
    shutil.rmtree(run / "rosbag")
    (run / "trace.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:3] + rows[4:]))
    assert main(["export", str(run)]) == 2
    _one_line(capsys, "trace.jsonl")


def _chunked_recording(tmp_path: Path) -> tuple[bytes, list[dict[str, Any]], dict[str, Any]]:
    """A recording with a chunk per record (the finest recovery), its MCAP bytes, rows and setup."""
    setup, rows, summary = _rows()
    bag = tmp_path / "rec"
    sink = BagSink(bag, "mcap", "seed: 0\n", flush_period_s=0.0)
    sink.on_start(setup)
    for row in rows:
        sink.on_iteration(row)
    sink.close(summary)
    return next(bag.glob("*.mcap")).read_bytes(), rows, setup


def _record_ends(data: bytes) -> list[tuple[int, int]]:
    """(op, end offset) of every top-level MCAP record after the magic."""
    import struct

    out, off = [], 8
    while off + 9 <= len(data):
        (n,) = struct.unpack_from("<Q", data, off + 1)
        out.append((data[off], off + 9 + n))
        off += 9 + n
    return out


def test_a_bag_cut_in_its_header_or_before_its_first_chunk_says_it_is_truncated(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """(Before: "topic /dloctl/setup is missing: not a dloctl recording" for every such cut past the magic.)"""
    data, rows, setup = _chunked_recording(tmp_path)
    ends = _record_ends(data)
    header_end = ends[0][1]
    first_chunk_end = next(end for op, end in ends if op == 0x06)
    assert ends[0][0] == 0x01
    cuts = {"magic": 5, "header": 8, "header record": header_end - 3, "first chunk": header_end + 40,
            "first chunk's end": first_chunk_end - 1}
    for what, n in cuts.items():
        d = tmp_path / what.replace(" ", "_").replace("'", "")
        d.mkdir()
        (d / "cut.mcap").write_bytes(data[:n])
        where = "within its header" if n < header_end else "before its first complete chunk"
        with pytest.raises(BagReadError, match=rf"cut\.mcap is truncated \(cut at byte {n}, {where}\): nothing was recorded"):
            load_rows(d)
        assert main(["replay", str(d)]) == 2
        _one_line(capsys, "truncated", f"cut at byte {n}")
    # the first chunk complete (start messages only) but no cycle: truncated too, not "not a dloctl recording"
    d = tmp_path / "start_only"
    d.mkdir()
    (d / "cut.mcap").write_bytes(data[:first_chunk_end])
    with pytest.raises(BagReadError, match=r"truncated .*: it ends after the recording's start, before the first cycle"):
        load_rows(d)
    # a complete file is not "truncated"; a cut one after some cycles says what was read
    assert load_rows(tmp_path / "rec").truncated == ""
    d = tmp_path / "half"
    d.mkdir()
    (d / "cut.mcap").write_bytes(data[: len(data) // 2])
    got = load_rows(d)
    assert 0 < len(got.rows) < len(rows) and got.truncated.startswith(f"{d / 'cut.mcap'} is truncated (cut at byte {len(data) // 2};")


def test_mcap_messages_carry_increasing_sequence_numbers_per_channel(tmp_path: Path) -> None:
    """Read by the independent ``mcap`` reader: per channel 1, 2, 3, ... in file order (rosbags alone
    writes 0 for every message); a recovered bag numbers them again."""
    import collections

    from mcap.reader import make_reader

    from dloctl.bag.reader import scan_mcap

    def sequences(path: Path) -> dict[str, list[int]]:
        seqs: dict[str, list[int]] = collections.defaultdict(list)
        with open(next(path.glob("*.mcap")), "rb") as fh:
            for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
                seqs[channel.topic].append(message.sequence)
        return seqs

    setup, rows, summary = _rows()
    many = [{**r, "iteration": i} for i, r in enumerate(rows * 12)]  # > 1 MiB: several chunks closed by rosbags
    write_recording(tmp_path / "big", "mcap", "seed: 0\n", setup, many, summary, EPOCH_NS)
    seqs = sequences(tmp_path / "big")
    assert len(seqs["/dloctl/record"]) == len(many) and seqs["/dloctl/config"] == [1]
    assert all(v == list(range(1, len(v) + 1)) for v in seqs.values()), {t: v[:5] for t, v in seqs.items()}
    assert (tmp_path / "big").stat().st_size and sum(1 for _ in (tmp_path / "big").glob("*.mcap")) == 1
    chunks = sum(1 for op, _ in _record_ends(next((tmp_path / "big").glob("*.mcap")).read_bytes()) if op == 0x06)
    assert chunks > 1  # the sequence survives rosbags closing its chunks
    data, _rows_, _ = _chunked_recording(tmp_path)
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "cut.mcap").write_bytes(data[: len(data) // 2])
    scan = scan_mcap(cut / "cut.mcap")
    assert scan.sequences and min(scan.sequences) >= 1
    fixed = recover(cut)
    assert all(v == list(range(1, len(v) + 1)) for v in sequences(fixed).values())


@pytest.mark.slow
def test_the_replay_of_a_cut_bag_says_it_ended_at_the_cut(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from omegaconf import OmegaConf

    from dloctl.commands.bag import replay_main
    from dloctl.config import compose_config
    from dloctl.loop.runner import build_trial

    cfg, rc = compose_config(["task.max_iterations=30", "object=rubber_band", "seed=3"])
    rc.run_dir = str(tmp_path / "run")
    bag = BagSink(tmp_path / "run" / "rosbag", "mcap", OmegaConf.to_yaml(cfg, resolve=True), flush_period_s=0.0)
    assert build_trial(rc, [bag]).run().iterations == 30
    data = next((tmp_path / "run" / "rosbag").glob("*.mcap")).read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "cut.mcap").write_bytes(data[: len(data) // 2])
    rec = load_rows(cut)
    n = len(rec.rows)
    assert 0 < n < 30 and rec.truncated
    capsys.readouterr()
    assert replay_main([str(cut), f"hydra.run.dir={tmp_path / 'replay'}", "ui=none"]) == 0
    out = capsys.readouterr().out
    assert f"the replay ended at the cut, after recorded cycle {n - 1} (t = " in out and "is truncated (cut at byte" in out
    total = json.loads((tmp_path / "replay" / "replay.json").read_text())
    assert total["cycles_replayed"] == total["cycles_recorded"] == n and total["cut_after_iteration"] == n - 1
    assert total["truncated"] == rec.truncated
