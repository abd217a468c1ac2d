"""Reading bags back (rosbags), without the application layers (the replay plugins use this module).

- :func:`read_messages`: ``(topic, type, bag time [ns], message)`` of a rosbag2 directory (MCAP or
  SQLite), a ROS 1 ``.bag`` file or a bare ``.mcap`` file; an MCAP without its summary (a recording
  killed mid-way) is read by scanning its complete chunks (:func:`scan_mcap`).
- :func:`recover`: such a killed MCAP recording re-written as a complete bag (``<bag>.recovered``).
- :func:`load_rows`: a dloctl recording's config, setup, trace rows and summary, from a bag or a run
  directory.
- :func:`marker_frames`: marker positions per frame from our bags, run directories, mocap4ros2
  ``mocap4r2_msgs/msg/Markers`` bags, and per-marker ``PointStamped`` / ``PoseStamped`` topics.

Every failure is a :class:`BagReadError` (a ``ConfigError``) of one line naming the file or the topic.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from dloctl.bag.types import typestore
from dloctl.errors import ConfigError, EndOfStream

__all__ = [
    "BagReadError", "read_messages", "scan_mcap", "recover", "is_bag", "RecordingRows", "load_rows", "MarkerFrames",
    "marker_frames", "FORMATS", "T_RECORD", "EndOfRecording", "as_run_dir", "normalize_row",
]

T_RECORD, T_CONFIG, T_SETUP, T_SUMMARY = "/dloctl/record", "/dloctl/config", "/dloctl/setup", "/dloctl/summary"
FORMATS = ("auto", "dloctl", "run", "mocap4r2", "points")
MARKERS_TYPE = "mocap4r2_msgs/msg/Markers"
POINT_TYPES = ("geometry_msgs/msg/PointStamped", "geometry_msgs/msg/PoseStamped")


class BagReadError(ConfigError):
    """A bag or run directory that cannot be read as asked (one line naming the file or topic)."""


def _line(err: BaseException) -> str:
    """The first line of an error's message (rosbags' YAML errors span several)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


class EndOfRecording(EndOfStream):
    """A replayed recording has no more data: the stream has ended (raised by the replay plugins' reads).

    An :class:`~dloctl.errors.EndOfStream`: the loop stops the arms and ends the trial ``not_converged``
    with the reason "end of stream: end of recording ...", never a stale-data safety stop."""


# ---------------------------------------------------------------------------------------------- MCAP scan
@dataclass
class _Scan:
    schemas: dict[int, tuple[str, str]] = field(default_factory=dict)  # id -> (type name, definition)
    channels: dict[int, tuple[str, int]] = field(default_factory=dict)  # id -> (topic, schema id)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)  # (channel id, log time [ns], data)
    sequences: list[int] = field(default_factory=list)  # each message's MCAP sequence number (same order)
    complete: bool = False  # the footer was reached
    header: bool = False  # the header record (op 0x01) is complete
    chunks: int = 0  # complete chunks
    cut_at: int = -1  # a file without its footer: where its last complete record ends [bytes]
    size: int = 0  # the file's size [bytes]

    def truncation(self, path: Path) -> str:
        """"" for a complete file, else what was cut: within the header, before the first complete
        chunk, or later (the complete chunks are read)."""
        if self.complete:
            return ""
        where = f"{path} is truncated (cut at byte {self.size}"
        if not self.header:
            return where + ", within its header): nothing was recorded before the cut"
        if not self.messages:
            return where + ", before its first complete chunk): nothing was recorded before the cut"
        return where + f"; {self.chunks} complete chunks, the last ends at byte {self.cut_at}): a recording cut short"


def _string(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
    return buf[off + 4:off + 4 + n].decode("utf-8"), off + 4 + n


def _records(buf: bytes, off: int, scan: _Scan, nested: bool = False) -> None:
    """Parse MCAP records of ``buf`` from ``off``; stop at the first incomplete one (a truncated file)."""
    end = len(buf)
    while off + 9 <= end:
        op = buf[off]
        (length,) = struct.unpack_from("<Q", buf, off + 1)
        body_at = off + 9
        if body_at + length > end:
            return  # torn: the process died while this record was being written
        body = buf[body_at:body_at + length]
        off = body_at + length
        if not nested:
            scan.cut_at = off
        if op == 0x01 and not nested:  # header
            scan.header = True
        elif op == 0x03:  # schema
            (sid,) = struct.unpack_from("<H", body, 0)
            name, o = _string(body, 2)
            _enc, o = _string(body, o)
            (n,) = struct.unpack_from("<I", body, o)
            scan.schemas[sid] = (name, body[o + 4:o + 4 + n].decode("utf-8"))
        elif op == 0x04:  # channel
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = _string(body, 4)
            scan.channels[cid] = (topic, sid)
        elif op == 0x05:  # message
            cid, seq, log_time, _pub = struct.unpack_from("<HIQQ", body, 0)
            scan.messages.append((cid, log_time, bytes(body[22:])))
            scan.sequences.append(seq)
        elif op == 0x06 and not nested:  # chunk
            o = 8 + 8 + 8 + 4
            compression, o = _string(body, o)
            (size,) = struct.unpack_from("<Q", body, o)
            data = body[o + 8:o + 8 + size]
            if compression == "zstd":
                import zstandard

                data = zstandard.ZstdDecompressor().decompress(data)
            elif compression:
                raise BagReadError(f"MCAP chunk compression {compression!r} is not supported")
            _records(data, 0, scan, nested=True)
            scan.chunks += 1
        elif op == 0x02:  # footer
            scan.complete = True
            return


def scan_mcap(path: Path) -> _Scan:
    """Every complete schema, channel and message record of an MCAP file, also of one that was cut short
    (a killed recording: its last, torn record and the missing summary are ignored)."""
    try:
        buf = Path(path).read_bytes()
    except OSError as err:
        raise BagReadError(f"cannot read {path}: {err.strerror or err}") from None
    if len(buf) < 8:
        raise BagReadError(f"{path} is truncated (cut at byte {len(buf)}, within its header): nothing was recorded before the cut")
    if buf[:8] != b"\x89MCAP0\r\n":
        raise BagReadError(f"{path} is not an MCAP file (bad magic)")
    scan = _Scan(size=len(buf))
    try:
        _records(buf, 8, scan)
    except (struct.error, UnicodeDecodeError) as err:
        raise BagReadError(f"{path}: malformed MCAP record ({_line(err)})") from None
    return scan


def _mcap_of(path: Path) -> Path | None:
    """The .mcap file of a rosbag2 directory without metadata.yaml (or the file itself)."""
    if path.is_file() and path.suffix == ".mcap":
        return path
    if path.is_dir() and not (path / "metadata.yaml").exists():
        found = sorted(path.glob("*.mcap"))
        return found[0] if found else None
    return None


def is_bag(path: Path) -> bool:
    """A rosbag2 directory (metadata.yaml or an .mcap inside), a ROS 1 ``.bag`` file or an MCAP file (by their magic)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").exists() or any(path.glob("*.mcap"))
    try:
        with open(path, "rb") as fh:
            head = fh.read(13)
    except OSError:
        return False
    return head.startswith(b"\x89MCAP0\r\n") or (path.suffix == ".bag" and head.startswith(b"#ROSBAG V2.0\n"))


def read_messages(path: Path, topics: Sequence[str] | None = None,
                  status: dict[str, Any] | None = None) -> Iterator[tuple[str, str, int, Any]]:
    """``(topic, type name, bag time [ns], message)`` in time order; ``topics``: only these. ``status``
    (optional): its ``"truncated"`` is set to what was cut of an MCAP read by scanning (:meth:`_Scan.truncation`),
    "" when the file is complete."""
    path = Path(path)
    if not path.exists():
        raise BagReadError(f"no such bag: {path}")
    mcap = _mcap_of(path)
    if mcap is not None:
        yield from _scanned_messages(mcap, topics, status)
        return
    from rosbags.highlevel import AnyReader, AnyReaderError

    reader = AnyReader([path], default_typestore=typestore())
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001  # AnyReaderError, or what a malformed metadata.yaml raises
        found = sorted(path.glob("*.mcap")) if path.is_dir() else []
        if found and found[0].read_bytes()[:8] == b"\x89MCAP0\r\n":
            # metadata.yaml is there but the MCAP has no summary (cut short): read its complete chunks
            yield from _scanned_messages(found[0], topics, status)
            return
        raise BagReadError(f"cannot read the bag {path}: {_line(err)}") from None
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if not conns:
            return  # (rosbags reads every connection when given none)
        for conn, ns, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as err:  # noqa: BLE001  # rosbags' serde raises several types
                raise BagReadError(f"{path}: topic {conn.topic}: cannot decode a {conn.msgtype} message ({_line(err)})") from None
            yield conn.topic, conn.msgtype, ns, msg
    except AnyReaderError as err:
        raise BagReadError(f"cannot read the bag {path}: {_line(err)}") from None
    except (OSError, ValueError, KeyError, struct.error) as err:
        raise BagReadError(f"cannot read the bag {path}: {type(err).__name__}: {_line(err)}") from None
    finally:
        reader.close()


def _scanned_messages(mcap: Path, topics: Sequence[str] | None, status: dict[str, Any] | None = None) -> Iterator[tuple[str, str, int, Any]]:
    scan = scan_mcap(mcap)
    if status is not None:
        status["truncated"], status["messages"] = scan.truncation(mcap), len(scan.messages)
    ts = typestore()
    for cid, ns, data in sorted(scan.messages, key=lambda m: m[1]):
        topic, sid = scan.channels.get(cid, ("", 0))
        if topics is not None and topic not in topics:
            continue
        name = scan.schemas.get(sid, ("", ""))[0]
        if name not in ts.types:
            raise BagReadError(f"{mcap}: topic {topic}: type {name!r} of an incomplete bag is not known to dloctl")
        try:
            yield topic, name, ns, ts.deserialize_cdr(data, name)
        except Exception:  # noqa: BLE001
            raise BagReadError(f"{mcap}: topic {topic}: cannot decode a {name} message") from None


def recover(path: Path, out: Path | None = None) -> Path:
    """Re-write a killed MCAP recording (no summary, no metadata.yaml) as a complete bag at ``out``
    (default ``<path>.recovered``); every complete message is kept. Returns ``out``."""
    from dloctl.bag.writer import BagWriter

    path = Path(path)
    mcap = _mcap_of(path)
    if mcap is None:
        raise BagReadError(f"{path}: nothing to recover (not an MCAP recording without metadata.yaml)")
    scan = scan_mcap(mcap)
    out = Path(out) if out is not None else path.with_name(path.name + ".recovered")
    w = BagWriter(out, "mcap").open()
    try:
        for cid, ns, data in sorted(scan.messages, key=lambda m: m[1]):
            topic, sid = scan.channels[cid]
            w.write(topic, scan.schemas[sid][0], data, ns)  # CDR bytes as they were; sequence numbers counted again
    finally:
        w.close()
    return out


# ---------------------------------------------------------------------------------------------- dloctl recordings
@dataclass
class RecordingRows:
    """A dloctl recording as on disk: the resolved config (YAML text), setup.json, the trace rows
    (``to_row`` mappings, complete lines only), summary.json (None: none, e.g. killed), where from. The
    on-disk forms, as the bag writer and the run directory take them (plugins read recordings, and may
    not import the loop's types); a command types them with :mod:`dloctl.loop.records`
    (``RunSetup.from_dict``, ``from_row``, ``TrialSummary.from_dict``)."""

    path: Path
    kind: str  # "bag" or "run"
    config_yaml: str
    setup: dict[str, Any]
    rows: list[dict[str, Any]]
    summary: dict[str, Any] | None
    epoch_ns: int = 0  # bag time of the recording's start [ns]
    truncated: str = ""  # a bag read from a file cut short: what was cut (_Scan.truncation); "" when complete


def _nan_to_none(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [_nan_to_none(x) for x in v]
    if isinstance(v, dict):
        return {k: _nan_to_none(x) for k, x in v.items()}
    return v


def record_row(text: str) -> dict[str, Any]:
    """The trace row of a ``/dloctl/record`` message's JSON (:func:`normalize_row`). Records are written
    by orjson (no NaN literals: parsed as they are, ~10x faster); bags of earlier versions wrote NaN and
    Infinity, which only the standard parser reads. Raises ValueError."""
    try:
        return normalize_row(orjson.loads(text), finite=True)
    except orjson.JSONDecodeError:
        return normalize_row(json.loads(text))


def normalize_row(row: dict[str, Any], finite: bool = False) -> dict[str, Any]:
    """A recorded record as its trace.jsonl row (``dloctl.loop.records.to_row``): non-finite numbers as
    null, the per-marker errors and per-phase times also as ``error_<i>_mm`` / ``t_<phase>_ms`` columns.
    ``finite``: the row is known to hold no NaN or infinity (parsed JSON without such literals)."""
    out = dict(row) if finite else _nan_to_none(row)
    for i, e in enumerate(out.get("errors_mm") or []):
        out.setdefault(f"error_{i}_mm", e)
    timing = out.pop("timing_ms", None)
    for k, v in (timing or {}).items():
        out.setdefault(f"t_{k}_ms", v)
    if timing is not None:
        out["timing_ms"] = timing
    return out


def _run_rows(path: Path) -> RecordingRows:
    def text(name: str) -> str:
        try:
            return (path / name).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise BagReadError(f"{path / name}: missing; not a complete run directory") from None
        except (OSError, UnicodeDecodeError) as err:
            raise BagReadError(f"cannot read {path / name}: {_line(err)}") from None

    def obj(name: str, raw: str) -> dict[str, Any]:
        try:
            data = json.loads(raw)
        except ValueError as err:
            raise BagReadError(f"{path / name} is not valid JSON ({_line(err)})") from None
        if not isinstance(data, dict):
            raise BagReadError(f"{path / name} does not hold a JSON object")
        return data

    setup = obj("setup.json", text("setup.json"))
    rows = []
    for i, line in enumerate(text("trace.jsonl").splitlines()):
        try:
            row = orjson.loads(line)
        except ValueError:
            break  # a torn last line: a run killed mid-write
        if not isinstance(row, dict) or row.get("iteration") != i:
            raise BagReadError(f"{path / 'trace.jsonl'}: line {i + 1} is not iteration {i}")
        rows.append(row)
    summary = obj("summary.json", (path / "summary.json").read_text(encoding="utf-8")) if (path / "summary.json").exists() else None
    config = (path / "config.yaml").read_text(encoding="utf-8") if (path / "config.yaml").exists() else ""
    epoch = int((path / "setup.json").stat().st_mtime_ns)
    return RecordingRows(path, "run", config, setup, rows, summary, epoch)


def _bag_rows(path: Path) -> RecordingRows:
    config, setup, summary, rows = None, None, None, []
    epoch = 0
    topics = (T_CONFIG, T_SETUP, T_SUMMARY, T_RECORD)
    seen: set[str] = set()
    status: dict[str, Any] = {}
    for topic, _type, ns, msg in read_messages(path, topics, status):
        seen.add(topic)
        try:
            if topic == T_RECORD:
                rows.append(record_row(msg.row_json))
            elif topic == T_CONFIG:
                config, epoch = msg.data, ns
            elif topic == T_SETUP:
                setup = json.loads(msg.data)
            else:
                summary = json.loads(msg.data)
        except (ValueError, AttributeError) as err:
            raise BagReadError(f"{path}: topic {topic}: not a dloctl message ({_line(err)})") from None
    cut = str(status.get("truncated") or "")
    for topic in (T_SETUP, T_RECORD):
        if topic not in seen:
            if cut and not status.get("messages"):
                raise BagReadError(cut)
            if cut and seen:
                raise BagReadError(f"{cut}: it ends after the recording's start, before the first cycle (topic {topic} is missing)")
            raise BagReadError(f"{path}: topic {topic} is missing: not a dloctl recording "
                               "(marker topics of other drivers: perception=replay with perception.params.format=mocap4r2 or points)")
    if not all(isinstance(r, dict) and isinstance(r.get("iteration"), int) for r in rows):
        raise BagReadError(f"{path}: topic {T_RECORD}: a message without an iteration number")
    rows.sort(key=lambda r: r["iteration"])  # cycles of equal loop time (paused) share a stamp: storages may swap them
    for i, row in enumerate(rows):
        if row["iteration"] != i:
            raise BagReadError(f"{path}: topic {T_RECORD}: iteration {i} is missing (found {row['iteration']})")
    if not isinstance(setup, dict):
        raise BagReadError(f"{path}: topic {T_SETUP} does not hold a JSON object")
    return RecordingRows(path, "bag", config or "", setup, rows, summary, epoch, cut)


_CACHE: dict[tuple[str, int, int], RecordingRows] = {}


def _stamp(path: Path) -> tuple[str, int, int]:
    """(path, newest mtime [ns], total size) of a file or a directory's files: a recording read again
    unchanged is served from the cache."""
    files = [path] if path.is_file() else [f for f in path.iterdir() if f.is_file()]
    stats = [f.stat() for f in files]
    return str(path.resolve()), max((st.st_mtime_ns for st in stats), default=0), sum(st.st_size for st in stats)


def load_rows(path: Path) -> RecordingRows:
    """A dloctl recording from a bag (ours) or a run directory. Raises BagReadError.

    The result is shared (``dloctl replay`` reads one recording for its perception, its robot and the
    comparison): treat it as read-only. A file that changed since is read again."""
    path = Path(path)
    if not path.exists():
        raise BagReadError(f"no such bag or run directory: {path}")
    key = _stamp(path)
    if key in _CACHE:
        return _CACHE[key]
    if path.is_dir() and (path / "setup.json").exists() and (path / "trace.jsonl").exists():
        rec = _run_rows(path)
    elif is_bag(path):
        rec = _bag_rows(path)
    else:
        raise BagReadError(f"{path} is neither a bag (rosbag2 directory, .mcap, .bag) nor a run directory (setup.json, trace.jsonl)")
    _CACHE.clear()  # one recording at a time: a 60 s recording is ~30 MB of rows
    _CACHE[key] = rec
    return rec


# ---------------------------------------------------------------------------------------------- marker frames
@dataclass
class MarkerFrames:
    """Marker frames of a recording: ``times_s`` (n,) [s] from the first frame (or the loop's
    ``time_s`` of a dloctl recording), ``markers`` (n, n_c, 3) [m] (NaN: not seen)."""

    times_s: np.ndarray
    markers: np.ndarray
    seq: np.ndarray | None = None  # a dloctl recording's frame_seq per cycle
    age_s: np.ndarray | None = None  # ... and frame_age_s


def _rows_frames(rows: list[dict[str, Any]], where: str, n_markers: int) -> MarkerFrames:
    if not rows:
        raise BagReadError(f"{where}: the recording has no cycles")
    nan = float("nan")
    pts = np.array([[[nan if c is None else c for c in p] for p in r.get("markers") or [[nan] * 3] * n_markers] for r in rows], dtype=float)
    if pts.ndim != 3 or pts.shape[1:] != (n_markers, 3):
        raise BagReadError(f"{where}: recorded markers have shape {pts.shape[1:]}, the object has {n_markers} markers")
    times = np.array([r.get("time_s") if r.get("time_s") is not None else nan for r in rows], dtype=float)
    seq = np.array([int(r.get("frame_seq", i + 1)) for i, r in enumerate(rows)])
    age = np.array([float(r.get("frame_age_s") or 0.0) for r in rows])
    return MarkerFrames(times, pts, seq, age)


def marker_frames(path: Path, n_markers: int, fmt: str = "auto", topic: str = "", topic_map: Sequence[str] = (),
                  marker_ids: Sequence[int] = (), scale: float = 1.0) -> MarkerFrames:
    """The marker frames of ``path`` for an object with ``n_markers`` markers (in arclength order).

    ``fmt``: ``dloctl`` (our bag), ``run`` (a run directory), ``mocap4r2`` (``topic``, default
    ``/markers``: ``mocap4r2_msgs/msg/Markers``; ``marker_ids`` picks each of our markers by its
    ``marker_index``, default the first ``n_markers`` in message order), ``points`` (``topic_map``: one
    PointStamped or PoseStamped topic per marker; a frame per message of the first, the others' latest
    at or before it), ``auto`` (our bag or run directory; else mocap4r2 if it has such a topic, else
    points with ``topic_map``). Positions are multiplied by ``scale`` (e.g. 0.001 for mm).
    Raises BagReadError naming the file or topic."""
    path = Path(path)
    if fmt not in FORMATS:
        raise BagReadError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    ours = fmt in ("auto", "dloctl", "run") and path.exists() and _CACHE.get(_stamp(path)) is not None  # read as ours already
    if ours or fmt in ("auto", "dloctl", "run") and (fmt != "auto" or (path.is_dir() and (path / "trace.jsonl").exists())
                                                  or _has_topic(path, T_RECORD)):
        rec = load_rows(path)
        frames = _rows_frames(rec.rows, str(path), n_markers)
    elif fmt == "mocap4r2" or (fmt == "auto" and not topic_map):
        frames = _mocap_frames(path, topic or "/markers", n_markers, marker_ids)
    else:
        frames = _point_frames(path, topic_map, n_markers)
    frames.markers = frames.markers * scale if scale != 1.0 else frames.markers
    return frames


def _has_topic(path: Path, topic: str) -> bool:
    if not is_bag(path):
        return False
    mcap = _mcap_of(path)
    if mcap is not None:
        return any(t == topic for t, _ in scan_mcap(mcap).channels.values())
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([path], default_typestore=typestore()) as reader:
            return any(c.topic == topic for c in reader.connections)
    except Exception as err:  # noqa: BLE001  # AnyReaderError, or what a malformed metadata.yaml raises
        found = sorted(path.glob("*.mcap")) if path.is_dir() else []
        if found and found[0].read_bytes()[:8] == b"\x89MCAP0\r\n":
            return any(t == topic for t, _ in scan_mcap(found[0]).channels.values())
        raise BagReadError(f"cannot read the bag {path}: {_line(err)}") from None


def _mocap_frames(path: Path, topic: str, n_markers: int, marker_ids: Sequence[int]) -> MarkerFrames:
    times, frames = [], []
    for _t, typename, ns, msg in read_messages(path, [topic]):
        if typename != MARKERS_TYPE:
            raise BagReadError(f"{path}: topic {topic} carries {typename}, not {MARKERS_TYPE}")
        pts = np.full((n_markers, 3), np.nan)
        if marker_ids:
            by_id = {int(m.marker_index): m for m in msg.markers}
            chosen = [by_id.get(int(i)) for i in marker_ids]
        else:
            chosen = list(msg.markers[:n_markers]) + [None] * max(0, n_markers - len(msg.markers))
        for j, m in enumerate(chosen[:n_markers]):
            if m is not None:
                pts[j] = (m.translation.x, m.translation.y, m.translation.z)
        times.append(ns)
        frames.append(pts)
    if not frames:
        raise BagReadError(f"{path}: topic {topic} is missing or empty (mocap4r2_msgs/msg/Markers expected; "
                           "other topics: perception.params.topic=..., or format=points with a topic_map)")
    if marker_ids and len(marker_ids) != n_markers:
        raise BagReadError(f"marker_ids has {len(marker_ids)} entries for {n_markers} markers; give one per marker")
    t = np.array(times, dtype=np.int64)
    return MarkerFrames((t - t[0]) / 1e9, np.array(frames))


def _point_frames(path: Path, topic_map: Sequence[str], n_markers: int) -> MarkerFrames:
    if len(topic_map) != n_markers:
        raise BagReadError(f"topic_map has {len(topic_map)} topics for {n_markers} markers; give one PointStamped/PoseStamped topic per marker")
    per: dict[str, list[tuple[int, tuple[float, float, float]]]] = {t: [] for t in topic_map}
    for topic, typename, ns, msg in read_messages(path, list(topic_map)):
        if typename not in POINT_TYPES:
            raise BagReadError(f"{path}: topic {topic} carries {typename}, not PointStamped or PoseStamped")
        p = msg.point if typename == POINT_TYPES[0] else msg.pose.position
        per[topic].append((ns, (p.x, p.y, p.z)))
    for topic, msgs in per.items():
        if not msgs:
            raise BagReadError(f"{path}: topic {topic} is missing or empty")
    first = per[topic_map[0]]
    frames = np.full((len(first), n_markers, 3), np.nan)
    for j, topic in enumerate(topic_map):
        stamps = np.array([m[0] for m in per[topic]], dtype=np.int64)
        vals = np.array([m[1] for m in per[topic]])
        for i, (ns, _) in enumerate(first):
            k = int(np.searchsorted(stamps, ns, side="right")) - 1
            if k >= 0:
                frames[i, j] = vals[k]
    t = np.array([m[0] for m in first], dtype=np.int64)
    return MarkerFrames((t - t[0]) / 1e9, frames)


def as_run_dir(rec: RecordingRows, out: Path) -> Path:
    """Write a recording's files as a run directory at ``out`` (created; must not hold a run): config.yaml,
    setup.json, trace.jsonl (complete lines) and summary.json if the recording has one. Returns ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "trace.jsonl").exists():
        raise BagReadError(f"{out} already holds a run; give an empty directory")
    (out / "config.yaml").write_text(rec.config_yaml, encoding="utf-8")
    (out / "setup.json").write_text(json.dumps(rec.setup), encoding="utf-8")
    with open(out / "trace.jsonl", "w", encoding="utf-8") as fh:
        for row in rec.rows:
            fh.write(json.dumps(row) + "\n")
    if rec.summary is not None:
        (out / "summary.json").write_text(json.dumps(rec.summary, indent=2), encoding="utf-8")
    return out
