"""viz=foxglove (issue 27): a real WebSocket client against `dloctl run viz=foxglove` in a subprocess.

The client speaks the Foxglove WebSocket protocol (ws-protocol's spec: serverInfo, advertise, subscribe,
binary MessageData = opcode 0x01, subscription id u32 LE, log time u64 LE, payload). foxglove-sdk 0.30's
server accepts only the subprotocol ``foxglove.sdk.v1`` (the same protocol as ``foxglove.websocket.v1``
under its new name); the client offers both and records which one the server chose. SceneUpdate and
FrameTransforms come protobuf-encoded: they are decoded here with the FileDescriptorSet the server
advertises, by a small descriptor-driven decoder (google.protobuf is not a dependency), and compared with
the run's trace.jsonl: the same floats, bit for bit (the protobuf fields are doubles).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")

DLOCTL = [sys.executable, "-m", "dloctl.cli"]
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
TOPICS = {"/dloctl/scene", "/dloctl/tf", "/dloctl/errors", "/dloctl/stability", "/dloctl/jacobian", "/dloctl/stream"}
# the columns of a trace row that depend on the wall clock, not on the run's inputs
WALL_COLUMNS = {"wall_s", "timing_ms", "period_s", "overrun", "command_sent_s", "command_latency_ms", "frame_latency_ms"}


# ---------------------------------------------------------------------------------------- protobuf
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """(field number, wire type, raw value) of a protobuf message: varint int, fixed64/32 bytes, or
    the length-delimited bytes."""
    out, i = [], 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v, i = buf[i:i + 8], i + 8
        elif wt == 2:
            n, i = _varint(buf, i)
            v, i = buf[i:i + n], i + n
        elif wt == 5:
            v, i = buf[i:i + 4], i + 4
        else:
            raise ValueError(f"wire type {wt} not supported")
        out.append((num, wt, v))
    return out


class Descriptors:
    """Message types of a FileDescriptorSet (descriptor.proto's field numbers), and a decoder of their
    messages to dicts (field name -> value; repeated fields as lists; absent fields absent)."""

    SCALARS = {1: ("d", 8), 2: ("f", 4), 6: ("Q", 8), 7: ("I", 4), 15: ("i", 4), 16: ("q", 8)}

    def __init__(self, fds: bytes) -> None:
        self.messages: dict[str, dict[int, tuple[str, int, int, str]]] = {}
        for num, _, file_bytes in _fields(fds):
            if num != 1:
                continue
            package, types = "", []
            for fnum, _, v in _fields(file_bytes):
                if fnum == 2:
                    package = v.decode()
                elif fnum == 4:
                    types.append(v)
            for t in types:
                self._add(package, t)

    def _add(self, scope: str, desc: bytes) -> None:
        name, fields, nested = "", {}, []
        for num, _, v in _fields(desc):
            if num == 1:
                name = v.decode()
            elif num == 2:
                fname, number, label, ftype, tname = "", 0, 1, 0, ""
                for n2, _, v2 in _fields(v):
                    if n2 == 1:
                        fname = v2.decode()
                    elif n2 == 3:
                        number = v2
                    elif n2 == 4:
                        label = v2
                    elif n2 == 5:
                        ftype = v2
                    elif n2 == 6:
                        tname = v2.decode().lstrip(".")
                fields[number] = (fname, label, ftype, tname)
            elif num == 3:
                nested.append(v)
        full = f"{scope}.{name}" if scope else name
        self.messages[full] = fields
        for n in nested:
            self._add(full, n)

    def decode(self, type_name: str, buf: bytes) -> dict[str, Any]:
        spec = self.messages[type_name]
        out: dict[str, Any] = {}
        for num, wt, v in _fields(buf):
            if num not in spec:
                continue
            fname, label, ftype, tname = spec[num]
            if ftype == 11:
                values = [self.decode(tname, v)]
            elif ftype in (9,):
                values = [v.decode()]
            elif ftype == 12:
                values = [bytes(v)]
            elif ftype in self.SCALARS:
                fmt, size = self.SCALARS[ftype]
                raw = v if wt != 2 else v  # packed (wt 2) or one value
                values = list(struct.unpack(f"<{len(raw) // size}{fmt}", raw))
            else:  # varints: int32/64, uint32/64, bool, enum (sint* not used by these schemas)
                if wt == 2:
                    values, i = [], 0
                    while i < len(v):
                        x, i = _varint(v, i)
                        values.append(x)
                else:
                    values = [v]
                if ftype in (3, 5):  # two's complement
                    values = [x - (1 << 64) if x >= 1 << 63 else x for x in values]
                if ftype == 8:
                    values = [bool(x) for x in values]
            if label == 3:
                out.setdefault(fname, []).extend(values)
            else:
                out[fname] = values[-1]
        return out


# ---------------------------------------------------------------------------------------- client
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Received:
    def __init__(self) -> None:
        self.subprotocol = ""
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self.messages: dict[str, list[tuple[int, bytes, int]]] = {}  # topic -> (log time ns, payload, receipt Unix ns)
        self.texts: list[dict[str, Any]] = []
        self.close_code: int | None = None
        self.close_frame = False  # the server sent a close frame (a clean close; 1006 would be a dropped connection)
        self.descriptors: dict[str, Descriptors] = {}

    def decoded(self, topic: str) -> list[tuple[int, Any]]:
        ch = next(c for c in self.channels.values() if c["topic"] == topic)
        out = []
        for stamp, payload, _ in self.messages.get(topic, []):
            if ch["encoding"] == "json":
                out.append((stamp, json.loads(payload)))
            else:
                assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
                d = self.descriptors.setdefault(topic, Descriptors(base64.b64decode(ch["schema"])))
                out.append((stamp, d.decode(ch["schemaName"], payload)))
        return out


async def connect(port: int, timeout_s: float = 120.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, compression=None,
                                            max_size=None, open_timeout=5)
        except (TimeoutError, OSError, websockets.exceptions.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.02)


HOSTILE = [  # what a client could try to change the run with: every op the protocol has, and garbage
    {"op": "setParameters", "parameters": [{"name": "controller.gain", "value": 5.0}], "id": "p1"},
    {"op": "getParameters", "parameterNames": ["controller.gain"], "id": "p2"},
    {"op": "subscribeParameterUpdates", "parameterNames": ["controller.gain"]},
    {"op": "advertise", "channels": [{"id": 1, "topic": "/dloctl/command", "encoding": "json", "schemaName": "x"}]},
    {"op": "subscribeConnectionGraph"},
    {"op": "fetchAsset", "uri": "file:///etc/passwd", "requestId": 1},
    {"op": "callService", "serviceId": 1, "callId": 1, "encoding": "json", "data": ""},
    {"op": "playbackControl", "playbackCommand": "pause"},
]


async def watch(port: int, hostile: bool = False) -> Received:
    """Connect (retrying until the server is up), subscribe to every channel, read until the server
    closes; with ``hostile``, also send every client operation of the protocol and some binary ones."""
    got = Received()
    ws = await connect(port)
    got.subprotocol = ws.subprotocol or ""
    try:
        async for raw in ws:
            recv_ns = time.time_ns()
            if isinstance(raw, bytes):
                assert raw[0] == 0x01, f"binary opcode {raw[0]}"
                sub, stamp = struct.unpack_from("<IQ", raw, 1)
                got.messages.setdefault(got.channels[sub]["topic"], []).append((stamp, raw[13:], recv_ns))
                continue
            msg = json.loads(raw)
            got.texts.append(msg)
            if msg["op"] == "serverInfo":
                got.server_info = msg
            elif msg["op"] == "advertise":
                new = [c for c in msg["channels"] if c["id"] not in got.channels]
                got.channels.update({c["id"]: c for c in msg["channels"]})
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in new]}))
                if hostile:
                    for m in HOSTILE:
                        await ws.send(json.dumps(m))
                    await ws.send(b"\x01" + struct.pack("<I", 1) + b'{"gain": 5}')  # client MessageData on the advertised channel
                    await ws.send(b"\x02" + struct.pack("<III", 1, 1, 4) + b"json" + b"{}")  # service call request
                    await ws.send("not json")
    except websockets.exceptions.ConnectionClosed:
        pass
    got.close_code, got.close_frame = ws.close_code, ws.protocol.close_rcvd is not None
    return got


def start_run(tmp_path: Path, port: int, *extra: str, name: str = "run") -> tuple[subprocess.Popen[str], Path]:
    run_dir = tmp_path / name
    proc = subprocess.Popen([*DLOCTL, "run", "ui=console", "viz=foxglove", f"viz.port={port}", *extra, f"hydra.run.dir={run_dir}"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, run_dir


def trace(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines() if line.strip()]


def _xyz(d: dict[str, Any]) -> list[float]:
    return [float(d.get("x", 0.0)), float(d.get("y", 0.0)), float(d.get("z", 0.0))]


def _iteration(scene: dict[str, Any]) -> int:
    """The cycle a decoded SceneUpdate shows (every entity's metadata says it; the markers' is read)."""
    markers = next(e for e in scene["entities"] if e["id"] == "markers")
    return int(next(kv["value"] for kv in markers["metadata"] if kv["key"] == "iteration"))


def _rotvec_of(q: dict[str, Any]) -> list[float]:
    x, y, z, w = (float(q.get(k, 0.0)) for k in "xyzw")
    s = math.sqrt(x * x + y * y + z * z)
    angle = 2 * math.atan2(s, w)
    return [0.0, 0.0, 0.0] if s < 1e-15 else [x / s * angle, y / s * angle, z / s * angle]


# ---------------------------------------------------------------------------------------- tests
RUN_ARGS = ("viz.rate_hz=1000",)  # faster than the simulated loop runs here: every cycle is due for display


@pytest.fixture(scope="module")
def streamed_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One converging run (steel cable, bi-arm, seed 0) watched by a hostile client from its start to
    its end, and the same run without a viewer for comparison."""
    tmp = tmp_path_factory.mktemp("viz")
    port = free_port()
    # the reference first, to its end: on a fresh install it also compiles the numeric kernels (numba, ~30 s),
    # which would otherwise hold the watched run's publisher thread off the GIL for seconds while the loop
    # ran on (a cold-cache CI run streamed 5 of 611 cycles, the rest dropped as "publisher behind")
    ref = subprocess.Popen([*DLOCTL, "run", "ui=none", f"hydra.run.dir={tmp / 'ref'}"], cwd=tmp, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    ref.communicate(timeout=300)
    proc, run_dir = start_run(tmp, port, *RUN_ARGS)
    got = asyncio.run(asyncio.wait_for(watch(port, hostile=True), 300))
    out, err = proc.communicate(timeout=300)
    return {"proc": proc, "out": out, "err": err, "run_dir": run_dir, "got": got, "ref": ref, "ref_dir": tmp / "ref", "port": port}


def test_view_only_server_info(streamed_run: dict[str, Any]) -> None:
    got = streamed_run["got"]
    assert got.subprotocol == "foxglove.sdk.v1"  # foxglove-sdk 0.30 speaks the protocol under its new name only
    assert got.server_info["capabilities"] == []  # no parameters, services, clientPublish, connectionGraph, time, playback
    assert "services" not in got.server_info or not got.server_info["services"]
    assert {c["topic"] for c in got.channels.values()} == TOPICS
    enc = {c["topic"]: (c["encoding"], c["schemaName"]) for c in got.channels.values()}
    assert enc["/dloctl/scene"] == ("protobuf", "foxglove.SceneUpdate")
    assert enc["/dloctl/tf"] == ("protobuf", "foxglove.FrameTransforms")
    assert all(enc[t][0] == "json" for t in TOPICS - {"/dloctl/scene", "/dloctl/tf"})
    # the hostile client's operations were each refused by the server (an error or warning status), none answered
    assert not [t for t in got.texts if t["op"] in ("parameterValues", "serviceCallResponse", "connectionGraphUpdate")]
    refusals = [t for t in got.texts if t["op"] == "status" and t["level"] >= 1]
    assert len(refusals) >= 4, got.texts


def test_hostile_client_does_not_change_the_run(streamed_run: dict[str, Any]) -> None:
    """Everything the run computed is what the same run computed without a viewer, bit for bit."""
    assert streamed_run["proc"].returncode == 0, streamed_run["err"]
    assert streamed_run["ref"].returncode == 0
    watched, ref = trace(streamed_run["run_dir"]), trace(streamed_run["ref_dir"])
    assert len(watched) == len(ref) > 100
    for a, b in zip(watched, ref, strict=True):
        da = {k: v for k, v in a.items() if k not in WALL_COLUMNS and not k.startswith("t_")}
        db = {k: v for k, v in b.items() if k not in WALL_COLUMNS and not k.startswith("t_")}
        assert da == db
    summary = json.loads((streamed_run["run_dir"] / "summary.json").read_text())
    assert summary["status"] == "converged"


def test_scene_matches_the_trace(streamed_run: dict[str, Any]) -> None:
    got, run_dir = streamed_run["got"], streamed_run["run_dir"]
    rows = {r["iteration"]: r for r in trace(run_dir)}
    setup = json.loads((run_dir / "setup.json").read_text())
    scenes = got.decoded("/dloctl/scene")
    assert len(scenes) > 50
    seen = set()
    for stamp, msg in scenes:
        entities = {e["id"]: e for e in msg["entities"]}
        assert all(e["frame_id"] == "world" for e in entities.values())
        it = _iteration(msg)
        assert it not in seen
        seen.add(it)
        row = rows[it]
        ts = entities["markers"]["timestamp"]
        assert int(ts.get("seconds", 0)) * 10**9 + int(ts.get("nanos", 0)) == stamp  # entity stamp = message log time
        assert [_xyz(s["pose"]["position"]) for s in entities["markers"]["spheres"]] == row["markers"]
        assert [_xyz(s["pose"]["position"]) for s in entities["model_points"]["spheres"]] == row["model_points"]
        assert [_xyz(s["pose"]["position"]) for s in entities["target_points"]["spheres"]] == setup["target"]
        if row["model_shape"]:
            assert [_xyz(p) for p in entities["model_rod"]["lines"][0]["points"]] == row["model_shape"]
        assert [_xyz(p) for p in entities["true_rod"]["lines"][0]["points"]] == row["true_shape"]
        assert [_xyz(p) for p in entities["goal_shape"]["lines"][0]["points"]] == setup["target_shape"]
    tfs = got.decoded("/dloctl/tf")
    # the same cycles on both channels, unless the server dropped some from a client that fell behind
    assert len(tfs) > 50
    by_stamp = {stamp: _iteration(msg) for stamp, msg in scenes}
    matched = [(stamp, msg) for stamp, msg in tfs if stamp in by_stamp]
    assert len(matched) >= min(len(tfs), len(scenes)) // 2
    for stamp, msg in matched:
        row = rows[by_stamp[stamp]]
        frames = {t["child_frame_id"]: t for t in msg["transforms"]}
        assert all(t["parent_frame_id"] == "world" for t in frames.values())
        for i, (g, tgt) in enumerate(zip(row["grippers"], row["targets"], strict=True)):
            for name, pose in ((f"gripper_{i}", g), (f"gripper_{i}_target", tgt)):
                assert _xyz(frames[name]["translation"]) == pose[:3]
                assert _rotvec_of(frames[name]["rotation"]) == pytest.approx(pose[3:], abs=1e-12)  # float rounding of the quaternion


def test_numbers_match_the_trace(streamed_run: dict[str, Any]) -> None:
    got, run_dir = streamed_run["got"], streamed_run["run_dir"]
    rows = {r["iteration"]: r for r in trace(run_dir)}
    setup = json.loads((run_dir / "setup.json").read_text())
    for _, m in got.decoded("/dloctl/errors"):
        row = rows[m["iteration"]]
        assert m["errors_mm"] == row["errors_mm"] and m["mean_mm"] == row["mean_error_mm"] and m["max_mm"] == row["max_error_mm"]
        assert m["tolerance_mm"] == setup["tolerance_mm"]
    for _, m in got.decoded("/dloctl/stability"):
        row = rows[m["iteration"]]
        for key, col in (("sigma_min", "sigma_min"), ("cosine", "cosine"), ("fold_margin", "fold_margin"), ("speed_scale", "speed_scale"),
                         ("gain", "gain")):
            assert m[key] == row[col], key  # NaN is null on both sides
    for _, m in got.decoded("/dloctl/jacobian"):
        assert {k: v for k, v in m.items() if k not in ("iteration", "time_s")} == rows[m["iteration"]]["jacobian_status"]


def test_one_message_per_streamed_cycle(streamed_run: dict[str, Any]) -> None:
    got, run_dir = streamed_run["got"], streamed_run["run_dir"]
    counts = json.loads((run_dir / "viz.json").read_text())
    rows = trace(run_dir)
    assert counts["cycles"] == len(rows)
    assert counts["cycles"] == counts["streamed"] + counts["skipped"] + counts["dropped"] + counts["failed"]
    assert counts["failed"] == 0
    stream = [m for _, m in got.decoded("/dloctl/stream")]
    seqs = [m["seq"] for m in stream]
    assert seqs[-1] == counts["streamed"]  # the client was there until the end: it got the last one
    iterations = {t: [m.get("iteration") for _, m in got.decoded(t)] for t in TOPICS - {"/dloctl/scene", "/dloctl/tf"}}
    cycles = {r["iteration"] for r in rows}
    kept_up = seqs == list(range(seqs[0], seqs[0] + len(seqs))) and all(
        len(got.messages[t]) == len(stream) for t in TOPICS)  # the server drops per channel: any channel short
    if kept_up:  # one message per streamed cycle on every channel
        for topic, its in iterations.items():
            assert its == [m["iteration"] for m in stream], topic  # every channel: the same cycles, once each, in order
    else:
        # the client fell behind on a loaded machine and the server dropped from its backlog (docs/foxglove.md):
        # what arrived is still each cycle at most once, in order, and a cycle of the run; seq shows the gaps
        assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False)) and len(seqs) >= counts["streamed"] // 4
        for topic, its in [*iterations.items(), *((t, [_iteration(m) for _, m in got.decoded(t)]) for t in ("/dloctl/scene",))]:
            assert all(b > a for a, b in zip(its, its[1:], strict=False)) and set(its) <= cycles, topic
    # end to end: the cycle handed to the viewer -> the client has it (same machine, same Unix clock)
    delays = sorted((recv - stamp) / 1e6 for stamp, _, recv in got.messages["/dloctl/stream"])
    median, worst = delays[len(delays) // 2], delays[-1]
    print(f"\nend-to-end delay cycle -> client: median {median:.2f} ms, max {worst:.2f} ms over {len(delays)} cycles; "
          f"loop cost {counts['loop_cost_us']}")
    assert 0 < median <= worst  # stamps on one clock, the message after the cycle (how long: a benchmark's question, docs/foxglove.md)
    assert got.close_frame and got.close_code != 1006  # the server closed the connection cleanly at the end
    assert any(t["op"] == "status" and "trial ended: converged" in t["message"] for t in got.texts)
    assert "dloctl: viewer ws://127.0.0.1:" in streamed_run["out"] and "streamed" in streamed_run["out"]
    assert counts["loop_cost_us"]["mean"] <= 50


def _raw_stalled_client(port: int) -> socket.socket:
    """A client that subscribes to everything and then never reads (a tiny receive buffer)."""
    deadline = time.monotonic() + 120
    while True:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            s.connect(("127.0.0.1", port))
            break
        except OSError:
            s.close()
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    payload = json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in range(1, 20)]}).encode()
    mask = os.urandom(4)
    frame = bytes([0x81, 0x80 | 126]) + struct.pack(">H", len(payload)) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    s.sendall(frame)
    return s


@pytest.mark.xdist_group("realtime")
def test_a_stalled_client_does_not_slow_the_loop(tmp_path: Path) -> None:
    """clock=realtime at 100 Hz, every cycle streamed, a client that subscribed to everything and never
    reads (4 KiB receive buffer): all 300 cycles run and the publisher never waited on the server
    (nothing dropped on dloctl's side: a publisher held up even 40 ms would have dropped cycles); the
    server holds what the client does not read in its own bounded backlog (1024 messages per client,
    then it drops the oldest) and the socket's buffers, and the run ends and closes as usual."""
    port = free_port()
    proc, run_dir = start_run(tmp_path, port, "clock=realtime", "record=none", "viz.rate_hz=1000", "task.max_iterations=300",
                              "task.tolerance_mm=0.001")
    stalled = _raw_stalled_client(port)
    try:
        out, err = proc.communicate(timeout=300)
        stalled.settimeout(2.0)
        received = 0
        with contextlib.suppress(OSError):
            while chunk := stalled.recv(65536):  # what the server still sends it, now that it reads
                received += len(chunk)
    finally:
        stalled.close()
    assert proc.returncode == 3, err  # the iteration limit: not converged
    summary = json.loads((run_dir / "summary.json").read_text())
    counts = json.loads((run_dir / "viz.json").read_text())
    assert summary["iterations"] == counts["cycles"] == 300
    assert counts["dropped"] == 0 and counts["failed"] == 0 and counts["streamed"] == 300
    # a loop held up by the client would take far longer; the slack is for a loaded machine (2 shared cores)
    assert summary["wall_s"] < 2 * 300 * 0.01 + (summary.get("first_cycle_s") or 0) + 3.0
    assert counts["loop_cost_us"]["mean"] <= 50
    print(f"\nstalled client: got {received} bytes; {summary['overruns']} overruns of 300, wall {summary['wall_s']:.2f} s, "
          f"loop cost {counts['loop_cost_us']}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_server_closes_on_interrupt(tmp_path: Path, sig: signal.Signals) -> None:
    port = free_port()
    proc, run_dir = start_run(tmp_path, port, "clock=realtime", "record=none", "task.max_iterations=100000", "task.timeout_s=600")

    async def watch_then_signal() -> Received:
        ws = await connect(port)
        got = Received()
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            async for raw in ws:
                msg = json.loads(raw) if isinstance(raw, str) else None
                if msg and msg["op"] == "advertise":
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in msg["channels"]]}))
                if isinstance(raw, bytes):
                    got.messages.setdefault("any", []).append((0, raw, 0))
                    if len(got.messages["any"]) == 30:
                        proc.send_signal(sig)
        got.close_code, got.close_frame = ws.close_code, ws.protocol.close_rcvd is not None
        return got

    got = asyncio.run(asyncio.wait_for(watch_then_signal(), 300))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert got.close_frame and got.close_code != 1006
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "interrupted"
    counts = json.loads((run_dir / "viz.json").read_text())
    assert counts["cycles"] == counts["streamed"] + counts["skipped"] + counts["dropped"] + counts["failed"]
    with socket.socket() as s:  # the port is free again
        s.bind(("127.0.0.1", port))


def test_server_closes_on_a_safety_stop(tmp_path: Path) -> None:
    """The perception freezes at 0.3 s: the supervisor stops the trial; the viewer says so and closes."""
    port = free_port()
    proc, run_dir = start_run(tmp_path, port, "object=rubber_band", "seed=3", "perception.params.freeze_after_s=0.3",
                              "controller.safety.stale_timeout_s=0.2")
    got = asyncio.run(asyncio.wait_for(watch(port), 300))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 3, err
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "safety_stop"
    assert got.close_frame and got.close_code != 1006
    assert any(t["op"] == "status" and "trial ended: safety_stop" in t["message"] for t in got.texts)
    assert (run_dir / "viz.json").exists()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


@pytest.mark.parametrize(("arg", "key"), [
    ("viz.port=-1", "viz.port"),
    ("viz.port=70000", "viz.port"),
    ("viz.rate_hz=0", "viz.rate_hz"),
    ("viz.host=a b", "viz.host"),
    ("viz=bogus", "foxglove"),
    ("viz.prot=9000", "viz.port"),
])
def test_bad_viz_values(tmp_path: Path, arg: str, key: str) -> None:
    r = subprocess.run([*DLOCTL, "run", arg, f"hydra.run.dir={tmp_path / 'r'}"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and lines[0].startswith("dloctl: error:"), r.stderr


def test_port_in_use_is_one_line_before_anything_moves(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([*DLOCTL, "run", "viz=foxglove", f"viz.port={port}", f"hydra.run.dir={tmp_path / 'r'}"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "viz: cannot listen on 127.0.0.1:" in lines[0], r.stderr
    assert not (tmp_path / "r" / "trace.jsonl").exists() or not (tmp_path / "r" / "trace.jsonl").read_text()


def test_viz_shorthand_and_default() -> None:
    from dloctl.config import compose_config
    from dloctl.services import rewrite_overrides

    assert rewrite_overrides(["viz=foxglove", "viz.port=9000"]) == ["viz.kind=foxglove", "viz.port=9000"]
    rc = compose_config([])[1]
    assert (rc.viz.kind, rc.viz.host, rc.viz.port) == ("none", "127.0.0.1", 8765)  # off by default, this machine only


def test_loop_cost_in_process() -> None:
    """The loop thread's cost of on_iteration at 100 Hz with a client subscribed to everything: wall
    time and the thread's CPU time per call (the wall time also holds what the OS and the GIL take)."""
    from dloctl.loop.records import RunSetup, from_row
    from dloctl.viz.sink import FoxgloveSink

    rows = _any_trace_rows()
    sink = FoxgloveSink(port=0, rate_hz=30)
    pts = rows[0]["markers"]
    sink.on_start(RunSetup("steel_cable", "biarm", 0, 2, [0.2, 0.4, 0.6, 0.8], len(pts), pts, pts, 1.0, 1.0, 0.01, "",
                           1e-3, 0.1, 0.5, [0.01, 1.0], 0.8))

    async def client() -> None:
        ws = await connect(sink.port)
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            async for raw in ws:
                if isinstance(raw, str) and json.loads(raw)["op"] == "advertise":
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                                    for c in json.loads(raw)["channels"]]}))

    import threading

    t = threading.Thread(target=lambda: asyncio.run(client()), daemon=True)
    t.start()
    time.sleep(0.3)
    records = [from_row(r) for r in rows]
    wall, cpu = [], []
    t_next = time.perf_counter()
    for k in range(300):
        rec = records[k % len(records)]
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        sink.on_iteration(rec)
        cpu.append((time.thread_time_ns() - c0) / 1e3)
        wall.append((time.perf_counter_ns() - w0) / 1e3)
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.perf_counter()))
    sink.close()
    wall.sort()
    cpu.sort()
    print(f"\non_iteration at 100 Hz, 30 Hz display, one client: wall median {wall[150]:.1f} µs p99 {wall[297]:.1f} max {wall[-1]:.1f}; "
          f"CPU median {cpu[150]:.1f} µs p99 {cpu[297]:.1f} max {cpu[-1]:.1f}; streamed {sink.streamed}, skipped {sink.skipped}, dropped {sink.dropped}")
    # the cost is printed, not asserted: a speed figure belongs to a benchmark (benchmarks/), not to a test
    assert sink.cycles == 300 == sink.streamed + sink.skipped + sink.dropped + sink.failed


def _any_trace_rows() -> list[dict[str, Any]]:
    """A few trace rows with the fields the scene needs (made here, not read from a run)."""
    import random

    rng = random.Random(1)
    rows = []
    for k in range(20):
        pts = [[rng.uniform(-0.3, 0.3) for _ in range(3)] for _ in range(4)]
        shape = [[rng.uniform(-0.3, 0.3) for _ in range(3)] for _ in range(21)]
        rows.append({"iteration": k, "time_s": k * 0.01, "wall_s": k * 0.01, "errors_mm": [1.0] * 4, "mean_error_mm": 1.0,
                     "max_error_mm": 1.0, "gamma_hat": [0.0] * 12, "gamma_next": [0.0] * 12,
                     "grippers": [[0.1, 0.0, 0.2, 0.0, 0.5, 0.0], [-0.1, 0.0, 0.2, 0.3, 0.0, 0.0]],
                     "targets": [[0.1, 0.0, 0.25, 0.0, 0.5, 0.0], [-0.1, 0.0, 0.25, 0.3, 0.0, 0.0]], "commands": [[0.0] * 6] * 2,
                     "sigma_min": 0.01, "cosine": 0.9, "gain": 0.1, "markers": pts, "model_points": pts, "model_shape": shape,
                     "true_shape": shape, "jacobian_status": {"model_error": 0.1}})
    return rows


def test_layout_file_shows_the_advertised_channels() -> None:
    from dloctl.viz.sink import SCHEMAS, layout_path
    from dloctl.viz.sink import TOPICS as SINK_TOPICS

    layout = json.loads(layout_path().read_text())
    assert set(SINK_TOPICS.values()) == TOPICS
    three_d = layout["configById"]["3D!dloctl-scene"]
    assert set(three_d["topics"]) == {"/dloctl/scene", "/dloctl/tf"}
    paths = [p["value"] for key, cfg in layout["configById"].items() if key.startswith("Plot!") for p in cfg["paths"]]
    assert paths
    for path in paths:
        topic, _, field = path.rpartition(".")
        name = topic.rsplit("/", 1)[-1]
        assert topic in TOPICS and field in SCHEMAS[name]["properties"], path
    ids = json.dumps(layout["layout"])
    assert all(key in ids for key in layout["configById"])  # every configured panel is placed


def test_tui_title_shows_the_viewer(tmp_path: Path) -> None:
    """ui=tui: the title line says where the viewer is (the app finds a sink with a viewer_address)."""
    from test_tui_support import SIZE, build_trial, run, text_of, until

    from dloctl.tui.app import TrialApp
    from dloctl.viz.sink import FoxgloveSink

    trial = build_trial(tmp_path, "task.timeout_s=0.3")
    viz = FoxgloveSink(port=0, run_dir=tmp_path)
    trial.sinks.append(viz)

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.finished, what="the end of the trial")
            assert f"viewer ws://127.0.0.1:{viz.port}" in text_of(app, "#title")

    try:
        run(scenario())
    finally:
        viz.close()
    counts = json.loads((tmp_path / "viz.json").read_text())
    assert counts["cycles"] == counts["streamed"] + counts["skipped"] + counts["dropped"] + counts["failed"] > 0


def test_numbers_read_the_typed_setup() -> None:
    """numbers() takes the trial's RunSetup (issue 25): its tolerance [mm] and σ_min threshold go into the
    errors and stability messages; before the setup is known (None) both are null, as a NaN would be."""
    from loop_helpers import full_setup

    from dloctl.loop.records import from_row
    from dloctl.viz.scene import numbers

    rec = from_row({"iteration": 4, "time_s": 0.04, "errors_mm": [2.0, 3.0], "mean_error_mm": 2.5, "max_error_mm": 3.0,
                    "sigma_min": 4e-3}, partial=True)
    msgs = numbers(rec, full_setup(tolerance_mm=0.5, sigma_threshold=2e-3))
    assert msgs["errors"]["tolerance_mm"] == 0.5 and msgs["errors"]["errors_mm"] == [2.0, 3.0]
    assert msgs["stability"]["sigma_threshold"] == 2e-3 and msgs["stability"]["sigma_min"] == 4e-3
    before = numbers(rec, None)
    assert before["errors"]["tolerance_mm"] is None and before["stability"]["sigma_threshold"] is None
    assert numbers(rec, full_setup(tolerance_mm=math.nan))["errors"]["tolerance_mm"] is None
