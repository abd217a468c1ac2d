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
    with pytest.raises(BagReadError, match=r"topic /dloctl/setup is missing"):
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
