"""NatNet benchmarks: ``python benchmarks/bench_natnet.py`` (``--quick`` for a smoke run,
``--fuzz N`` for the long fuzz campaign).

Measured, each with its reference from the same run and the ratio:

1. decode of a NatNet 4.1 FRAMEOFDATA with 10 labeled markers and 2 rigid bodies
   (:func:`dloctl.natnet.protocol.decode`) — goal <= 20 us median; reference: a field-by-field decoder
   written the way OptiTrack's sample client decodes (slices and ``int.from_bytes`` / ``struct.unpack``
   per field, one Python object per marker), on the same packet;
2. on loopback, the Motive emulator (``dloctl mocap serve``, its own process) streaming a 10-marker cable at 360 Hz to the ``optitrack``
   perception: per frame, emulator send -> datagram received (the emulator's send stamps and the
   client's receipt times, same clock) and datagram received -> control points available (decode,
   candidates, world transform, tracker) — goal <= 200 us median; the tracker's share is measured
   apart (its ``update`` on the same points), as is the decode's;
3. no frame lost at 360 Hz while a 100 Hz loop reads the perception and computes for 3 ms per cycle
   (the GIL held, as the control cycle holds it): frames sent vs received, gaps, decode errors.

``--fuzz N``: N mutated and generated packets (dloctl.natnet.fuzz.mutate over valid packets of every
message and version, plus random payloads behind valid headers) through the decoder in every
version: only NatNetError may come out; prints the count, the time per packet and the largest
allocation per packet byte (tracemalloc, on every 100th packet).
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from dloctl import registry  # noqa: E402
from dloctl.contracts import PluginContext  # noqa: E402
from dloctl.natnet.frames import FrameOfData, LabeledMarkers, RigidBodies  # noqa: E402
from dloctl.natnet.fuzz import mutate, seeds  # noqa: E402
from dloctl.natnet.protocol import NatNetError, decode, encode  # noqa: E402
from dloctl.natnet.wire import SUPPORTED_VERSIONS  # noqa: E402

N_MARKERS = 10
_SUFFIX = struct.Struct("<IIdQQQIIh")


def frame_41() -> bytes:
    rng = np.random.default_rng(0)
    lm = LabeledMarkers.build(50000 + np.arange(N_MARKERS), rng.normal(size=(N_MARKERS, 3)), np.full(N_MARKERS, 0.014),
                              np.full(N_MARKERS, 0x12), np.full(N_MARKERS, 2e-4))
    rb = RigidBodies.build([1, 2], rng.normal(size=(2, 3)))
    return encode(FrameOfData(1234, labeled_markers=lm, rigid_bodies=rb, stamp_camera_mid_exposure=1, stamp_transmit=2), (4, 1))


def reference_decode_41(data: bytes) -> dict:
    """Field by field, one Python object per item, as OptiTrack's sample client does (4.1 layout)."""
    i32 = lambda b: int.from_bytes(b, "little", signed=True)  # noqa: E731
    off = 4
    out: dict = {"frame": i32(data[off:off + 4])}
    off += 4
    for key in ("marker_sets", "unlabeled"):
        n = i32(data[off:off + 4])
        off += 8
        out[key] = []
        for _ in range(n):
            out[key].append(struct.unpack("<fff", data[off:off + 12]))
            off += 12
    n = i32(data[off:off + 4])
    off += 8
    bodies = []
    for _ in range(n):
        rid = i32(data[off:off + 4])
        pos = struct.unpack("<fff", data[off + 4:off + 16])
        rot = struct.unpack("<ffff", data[off + 16:off + 32])
        err = struct.unpack("<f", data[off + 32:off + 36])[0]
        param = struct.unpack("<h", data[off + 36:off + 38])[0]
        bodies.append({"id": rid, "pos": pos, "rot": rot, "err": err, "tracking": bool(param & 1)})
        off += 38
    out["rigid_bodies"] = bodies
    for key in ("skeletons", "assets"):
        out[key] = i32(data[off:off + 4])
        off += 8
    n = i32(data[off:off + 4])
    off += 8
    markers = []
    for _ in range(n):
        mid = i32(data[off:off + 4])
        pos = struct.unpack("<fff", data[off + 4:off + 16])
        size = struct.unpack("<f", data[off + 16:off + 20])[0]
        param = struct.unpack("<h", data[off + 20:off + 22])[0]
        res = struct.unpack("<f", data[off + 22:off + 26])[0]
        markers.append({"model": mid >> 16, "id": mid & 0xFFFF, "pos": pos, "size": size, "param": param, "residual": res})
        off += 26
    out["labeled"] = markers
    off += 16  # force plates, devices (empty)
    out["suffix"] = struct.unpack("<IIdQQQIIh", data[off:off + 50])
    return out


def per_call_us(fn: Callable[[], object], n: int, repeat: int = 7) -> float:
    """Per call [us]: the fastest of ``repeat`` batches of ``n`` (on a shared machine the minimum is
    the estimate least disturbed by other load)."""
    best = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best.append((time.perf_counter() - t0) / n * 1e6)
    return min(best)


def interleaved_us(a: Callable[[], object], b: Callable[[], object], n: int, rounds: int = 9) -> tuple[float, float]:
    """(a, b) per call [us], measured in alternating batches so both see the same machine load."""
    ta, tb = [], []
    for _ in range(rounds):
        ta.append(per_call_us(a, n, 1))
        tb.append(per_call_us(b, n, 1))
    return min(ta), min(tb)


def bench_decode(quick: bool) -> None:
    data = frame_41()
    n = 2000 if quick else 20000
    ours, ref = interleaved_us(lambda: decode(data, (4, 1)), lambda: reference_decode_41(data), n // 4)
    unit = per_call_us(lambda: _SUFFIX.unpack_from(data, 0), n)
    f = decode(data, (4, 1))
    r = reference_decode_41(data)
    assert isinstance(f, FrameOfData) and len(r["labeled"]) == len(f.labeled_markers) == N_MARKERS
    print(f"decode 4.1 frame ({N_MARKERS} labeled, 2 rigid bodies, {len(data)} B): {ours:7.2f} us   "
          f"reference (field by field) {ref:7.2f} us   ratio {ref / ours:5.2f}x   goal <= 20 us: {'met' if ours <= 20 else 'MISSED'}")
    print(f"  machine speed: one struct.unpack_from of the 50-byte suffix {unit:.3f} us (the decode costs {ours / unit:.0f} of them)")


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


def cable(n: int) -> np.ndarray:
    s = 0.05 * np.arange(1, n + 1)
    return np.column_stack([0.98 * s, 0.005 * np.sin(20 * s), 0.3 + 0.0 * s])


def bench_stream(quick: bool) -> None:
    duration = 3.0 if quick else 20.0
    marker_s = 0.05 * np.arange(1, N_MARKERS + 1)
    pts = cable(N_MARKERS)
    from dloctl.conformance import scene_context

    ctx0, _ = scene_context()
    ctx = PluginContext(model=ctx0.model, marker_s=marker_s, arms=2, rng=np.random.default_rng(0))
    received: list[tuple[int, float, float]] = []  # (frame number, sent [s], received [s]), perf_counter clock
    # the emulator runs in its own process (``dloctl mocap serve`` replaying a 10-marker trace), so its
    # frame building does not compete for this process's GIL; its send times are the frames' transmit
    # stamps (ticks of perf_counter_ns / 100: CLOCK_MONOTONIC, the same clock in both processes)
    tmp = Path(tempfile.mkdtemp(prefix="bench_natnet_"))
    (tmp / "trace.jsonl").write_text(json.dumps({"time_s": 0.0, "markers": pts.tolist()}) + "\n")
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "dloctl.cli", "mocap", "serve", "--command-port", str(port), "--rate", "360",
                               "--version", "4.1", "--latency", "0", "--run", str(tmp), "--duration", str(duration + 30)],
                              stdout=subprocess.PIPE, text=True)
    assert server.stdout is not None
    server.stdout.readline()
    try:
        p = registry.build("perception", "optitrack", {"command_port": port, "start_point": [0.0, 0.0, 0.3]}, ctx)
        p.open()
        client = p._client  # type: ignore[attr-defined]
        inner = client.on_frame

        def on_frame(rec):
            received.append((rec.frame.frame_number, rec.frame.stamp_transmit / 1e7, rec.received_s))
            inner(rec)

        client.on_frame = on_frame
        p.processing_s.clear()  # type: ignore[attr-defined]
        first = received[-1][0] if received else 0
        st0 = client.stats()
        # the loop at 100 Hz: reads, then (second half) 3 ms of GIL-holding compute, as the control cycle
        t_start = time.perf_counter()
        t_end = t_start + duration
        cycles, new = 0, 0
        last = -1
        split = -1
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            busy = t0 - t_start > duration / 2
            if busy and split < 0:
                split = len(p.processing_s)  # type: ignore[attr-defined]
            f = p.read(t0)
            new += f.seq != last
            last = f.seq
            while busy and time.perf_counter() - t0 < 0.003:
                pass
            cycles += 1
            time.sleep(max(0.0, 0.01 - (time.perf_counter() - t0)))
        time.sleep(0.05)
        p.close()
    finally:
        server.terminate()
        out, _ = server.communicate(timeout=10)
    st = client.stats()
    rows = [r for r in received if r[0] > first]
    proc_all = np.asarray(p.processing_s) * 1e6  # type: ignore[attr-defined]
    idle, proc = proc_all[:split], proc_all[split:]
    hop = np.asarray([(t - sent) * 1e6 for _, sent, t in rows])
    numbers = [k for k, _, _ in rows]
    lost = sorted(set(range(numbers[0], numbers[-1] + 1)) - set(numbers))  # the emulator drops none (no faults)
    # the shares: decode and tracker alone on the same data
    data = encode(FrameOfData(1, labeled_markers=LabeledMarkers.build(50000 + np.arange(N_MARKERS), pts)), (4, 1))
    t_decode = per_call_us(lambda: decode(data, (4, 1)), 500, 3)
    tracker = p.tracker  # type: ignore[attr-defined]
    t_track = per_call_us(lambda: tracker.update(pts), 200, 3)
    print(f"stream 360 Hz, {N_MARKERS} markers, {duration:.0f} s, loop 100 Hz reading, with 3 ms compute in the second half "
          f"({cycles} cycles, {new} new frames seen):")
    print(f"  emulator send -> datagram received:      median {np.median(hop):7.1f} us   p99 {np.percentile(hop, 99):7.1f} us   (n {len(hop)})")
    print(f"  datagram received -> control points, loop idle:  median {np.median(idle):7.1f} us   p99 {np.percentile(idle, 99):7.1f} us   "
          f"goal <= 200 us: {'met' if np.median(idle) <= 200 else 'MISSED'}   ratio goal/median {200 / np.median(idle):5.2f}")
    print(f"  datagram received -> control points, loop computing (GIL held 3 ms / 10 ms):  median {np.median(proc):7.1f} us   "
          f"p99 {np.percentile(proc, 99):7.1f} us   "
          f"goal <= 200 us: {'met' if np.median(proc) <= 200 else 'MISSED'}   ratio goal/median {200 / np.median(proc):5.2f}")
    print(f"    of which decode alone {t_decode:7.1f} us, tracker.update alone {t_track:7.1f} us, the rest (candidates, transform, "
          f"locking, waiting for the GIL) {max(0.0, np.median(idle) - t_decode - t_track):7.1f} us (idle loop)")
    print(f"  frames: sent {numbers[-1] - numbers[0] + 1} (numbers {numbers[0]}..{numbers[-1]}), received {len(numbers)}, lost {len(lost)}, "
          f"gaps counted as dropped "
          f"{st.dropped - st0.dropped}, decode errors {st.decode_errors}   goal no frame lost: {'met' if not lost else 'MISSED'}")


def fuzz(n: int) -> int:
    rng = np.random.default_rng(12345)
    base = seeds() + [p.read_bytes() for p in sorted((ROOT / "tests" / "data" / "natnet-motive2.1").glob("*.bin"))]
    ids = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 100]
    outcomes = {"decoded": 0, "NatNetError": 0}
    worst = 0.0
    t0 = time.perf_counter()
    tracemalloc.start()
    try:
        for i in range(n):
            if i % 4 == 3:  # generated: a valid header, random payload
                payload = rng.integers(0, 256, size=int(rng.integers(0, 400)), dtype=np.uint8).tobytes()
                data = struct.pack("<HH", ids[int(rng.integers(len(ids)))], len(payload)) + payload
            else:
                data = mutate(base[int(rng.integers(len(base)))], rng)
            version = SUPPORTED_VERSIONS[i % len(SUPPORTED_VERSIONS)]
            measure = i % 100 == 0
            if measure:
                tracemalloc.reset_peak()
                m0 = tracemalloc.get_traced_memory()[0]
            try:
                decode(data, version)
                outcomes["decoded"] += 1
            except NatNetError:
                outcomes["NatNetError"] += 1
            except Exception as err:  # noqa: BLE001  # the point: report anything else
                print(f"FAIL packet {i} (version {version}): {type(err).__name__}: {err}\n  {data.hex()}")
                return 1
            if measure:
                worst = max(worst, (tracemalloc.get_traced_memory()[1] - m0) / (len(data) + 1))
    finally:
        tracemalloc.stop()
    dt = time.perf_counter() - t0
    print(f"fuzz: {n} packets ({outcomes['decoded']} decoded, {outcomes['NatNetError']} NatNetError, no other exception) in "
          f"{dt:.1f} s ({dt / n * 1e6:.1f} us per packet, tracemalloc on); largest allocation {worst:.0f} B per packet byte")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--fuzz", type=int, default=0, metavar="N", help="run the fuzz campaign with N packets instead")
    args = ap.parse_args()
    if args.fuzz:
        return fuzz(args.fuzz)
    bench_decode(args.quick)
    bench_stream(args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
