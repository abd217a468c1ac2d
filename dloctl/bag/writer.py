"""Writing dloctl bags: :class:`BagWriter` (one bag, synchronous) and :func:`write_recording` (a whole run at once;
``dloctl export``). The loop's sink is :class:`dloctl.bag.sink.BagSink`.

Storages: ``mcap`` (rosbag2, MCAP), ``sqlite3`` (rosbag2, SQLite) — both directories with
``metadata.yaml`` — and ``rosbag1`` (a ROS 1 ``.bag`` file). rosbags refuses to overwrite: so does this.

Crash safety: the sink closes an MCAP chunk and flushes the file every ``flush_period_s`` of wall time
(SQLite: commits), so a process killed mid-recording leaves every message up to the last flush on disk;
:func:`dloctl.bag.reader.recover` turns such an MCAP (no summary, no ``metadata.yaml``) into a bag that
opens. A ROS 1 bag without its index (killed) is not recovered here.

Sequence numbers: every MCAP message record carries its channel's count, 1, 2, 3, … (rosbags writes 0;
:meth:`BagWriter.write` sets it in the pending chunk, see :func:`_set_sequence`), so a reader sees per
channel whether messages are missing. ROS 1 and SQLite bags have no such field.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dloctl.bag.topics import Message, cycle_messages, end_messages, setup_target, stamp_ns, start_messages
from dloctl.bag.types import typestore

__all__ = ["STORAGES", "BagWriter", "bag_path", "BagWriteError", "write_recording"]

STORAGES = ("mcap", "sqlite3", "rosbag1")
_MCAP_CHUNK_BYTES = 2**20  # rosbags closes its pending chunk once it holds more than this
_MESSAGE_HEAD = 9 + 2 + 4 + 8 + 8  # op, record length, channel id, sequence, log time, publish time
_SEQ = struct.Struct("<I")


class BagWriteError(OSError):
    """A bag could not be created or written (names the path and the cause)."""


def bag_path(run_dir: Path, storage: str) -> Path:
    """Where a run's bag goes: ``run_dir/rosbag`` (a rosbag2 directory) or ``run_dir/rosbag.bag`` (ROS 1)."""
    return Path(run_dir) / ("rosbag.bag" if storage == "rosbag1" else "rosbag")


class BagWriter:
    """One bag at ``path`` in ``storage`` (see :data:`STORAGES`); connections are added on first use.

    Raises BagWriteError (path exists, cannot be created, a write failed)."""

    def __init__(self, path: Path, storage: str = "mcap") -> None:
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
        self.path, self.storage = Path(path), storage
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self._sequence: dict[str, int] = {}  # per topic: the last MCAP sequence number written
        self.messages = 0
        self.custom: dict[str, str] = {}

    def open(self) -> BagWriter:
        try:
            if self.storage == "rosbag1":
                from rosbags.rosbag1 import Writer as Writer1

                self._writer = Writer1(self.path)
            else:
                from rosbags.rosbag2 import StoragePlugin, Writer

                plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
                self._writer = Writer(self.path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
            self._writer.open()
            storage: Any = getattr(self._writer, "storage", None)
            if hasattr(storage, "bio"):
                storage.bio.flush()  # the MCAP header on disk now: a bag killed before its first flush is still MCAP
        except Exception as err:  # noqa: BLE001  # rosbags' WriterError or an OSError: one line either way
            self._writer = None
            raise BagWriteError(f"cannot create the bag {self.path}: {err}") from None
        return self

    def write(self, topic: str, typename: str, msg: Any, ns: int) -> None:
        ts = typestore()
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self._writer.add_connection(topic, typename, typestore=ts)
        if isinstance(msg, bytes):  # already CDR (dloctl.bag.cdr)
            # (rosbags' cdr_to_ros1 would add a ROS 1 header's seq that the bag's ROS 2 definition lacks)
            data = ts.serialize_ros1(ts.deserialize_cdr(msg, typename), typename) if self.storage == "rosbag1" else msg
        else:
            data = ts.serialize_ros1(msg, typename) if self.storage == "rosbag1" else ts.serialize_cdr(msg, typename)
        if self.storage == "mcap":
            seq = self._sequence[topic] = self._sequence.get(topic, 0) + 1
            _write_sequenced(self._writer, conn, ns, data, seq)
        else:
            self._writer.write(conn, ns, data)
        self.messages += 1

    def write_all(self, messages: list[Message], ns: int) -> None:
        for topic, typename, msg in messages:
            self.write(topic, typename, msg, ns)

    def flush(self) -> None:
        """Put what was written so far on disk: close the pending MCAP chunk and flush the file; SQLite:
        commit. (Reaches into rosbags' storage writers; a storage without these is left alone.)"""
        storage = getattr(self._writer, "storage", None)
        if storage is None:
            return
        if hasattr(storage, "close_chunk") and storage.chunk.bio.tell():
            storage.close_chunk()
            storage.bio.flush()
        elif hasattr(storage, "conn"):
            storage.conn.commit()

    def close(self) -> None:
        """Close the bag (writes the MCAP summary / ``metadata.yaml`` / the ROS 1 index); idempotent."""
        w, self._writer = self._writer, None
        if w is None:
            return
        if self.custom and hasattr(w, "set_custom_data"):
            for k, v in self.custom.items():
                w.set_custom_data(k, v)
        try:
            w.close()
        except Exception as err:  # noqa: BLE001
            raise BagWriteError(f"cannot close the bag {self.path}: {err}") from None


def _write_sequenced(writer: Any, conn: Any, ns: int, data: bytes, seq: int) -> None:
    """``writer.write`` (rosbags' rosbag2 writer, MCAP storage), then the message record's sequence
    number set to ``seq``: rosbags appends the record to its pending chunk (an in-memory buffer,
    uncompressed until the chunk is closed, its CRC left 0 = unchecked) and writes sequence 0. The chunk
    is closed first when the record would make rosbags close it right after writing, so the record is
    still in the buffer when its number is set. A single message over 1 MiB (none of dloctl's) would
    fill a chunk alone and keeps sequence 0."""
    storage: Any = getattr(writer, "storage", None)
    chunk = getattr(storage, "chunk", None)
    bio = getattr(chunk, "bio", None)
    if bio is None:  # another storage layout (a rosbags version without these): no sequence numbers
        writer.write(conn, ns, data)
        return
    at = bio.tell()
    if at and at + _MESSAGE_HEAD + len(data) > _MCAP_CHUNK_BYTES:
        storage.close_chunk()
        chunk, bio, at = storage.chunk, storage.chunk.bio, 0
    writer.write(conn, ns, data)
    if storage.chunk is chunk:
        with bio.getbuffer() as view:  # (released at once: an exported buffer would stop the BytesIO from growing)
            if view[at] == 0x05:
                _SEQ.pack_into(view, at + 11, seq)


def write_recording(path: Path, storage: str, config_yaml: str, setup: Mapping[str, Any], rows: list[dict[str, Any]],
                    summary: dict[str, Any] | None, epoch_ns: int, shapes_period_s: float = 1 / 30) -> int:
    """Write a whole recording at once (``dloctl export``); returns the number of messages. The
    recording's on-disk forms (setup.json's mapping, trace rows, summary.json's mapping), as
    :class:`dloctl.bag.reader.RecordingRows` holds them: the bag modules do not import the loop's types
    (see :func:`dloctl.bag.topics.setup_target`)."""
    w = BagWriter(path, storage).open()
    try:
        w.write_all(start_messages(config_yaml, setup, epoch_ns), epoch_ns)
        next_shapes, ns = -math.inf, epoch_ns
        target = setup_target(setup)
        for row in rows:
            t = float(row["time_s"]) if row.get("time_s") is not None else 0.0
            shapes = t >= next_shapes
            if shapes:
                next_shapes = t + shapes_period_s
            ns = stamp_ns(epoch_ns, t)
            w.write_all(cycle_messages(row, ns, target, shapes), ns)
        if summary is not None:
            w.write_all(end_messages(summary), ns)
    finally:
        w.close()
    return w.messages

