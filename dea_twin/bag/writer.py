"""MCAP files in the rosbag2 layout, written synchronously or from a background thread.

:class:`McapBagFile` writes one MCAP file the way rosbag2 Jazzy's MCAP storage
does: header profile ``ros2``, ``ros2msg`` schemas with their dependencies,
``cdr`` channels carrying the ``offered_qos_profiles`` and ``topic_type_hash``
metadata, zstd-compressed chunks, and on :meth:`~McapBagFile.finish` a
``rosbag2`` metadata record whose ``serialized_metadata`` is the bag's
``metadata.yaml`` content (version 9), optionally also written beside the file.

:class:`ThreadedBagWriter` puts a queue and a writer thread in front of it: the
caller only appends to a deque (no I/O, no lock, no encoding), the thread
writes, closes a chunk at least every `flush_interval_s` (so a killed process
loses at most that much) and turns any I/O error into a status instead of an
exception in the caller.
"""
from __future__ import annotations

import atexit
import collections
import errno
import os
import threading
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import yaml

from .msgdefs import schema_text, type_hash
from ..runtime.osthread import name_this_thread

__all__ = ["BagWriteError", "QosProfile", "SENSOR_DATA_QOS", "RELIABLE_QOS", "qos_yaml",
           "McapBagFile", "ThreadedBagWriter", "WriterStatus", "LIBRARY"]

LIBRARY = "dea-twin"
ROSBAG2_VERSION = 9
# rmw's "infinite" duration, as rosbag2 writes unset deadline/lifespan/lease values
_INFINITE = {"sec": 9223372036, "nsec": 854775807}


class BagWriteError(OSError):
    """The bag cannot be created or written; the message says why and what to do."""


@dataclass(frozen=True)
class QosProfile:
    """The QoS a topic was offered with, as rosbag2 stores it."""

    reliability: str = "best_effort"   # or "reliable"
    durability: str = "volatile"       # or "transient_local"
    history: str = "keep_last"
    depth: int = 5

    def as_dict(self) -> dict[str, Any]:
        return {"history": self.history, "depth": self.depth,
                "reliability": self.reliability, "durability": self.durability,
                "deadline": dict(_INFINITE), "lifespan": dict(_INFINITE),
                "liveliness": "automatic", "liveliness_lease_duration": dict(_INFINITE),
                "avoid_ros_namespace_conventions": False}


SENSOR_DATA_QOS = QosProfile()
RELIABLE_QOS = QosProfile(reliability="reliable", depth=10)


def qos_yaml(profiles: tuple[QosProfile, ...]) -> str:
    """``offered_qos_profiles`` string in the rosbag2 version 9 form (string enums)."""
    if not profiles:
        return "[]"
    return yaml.safe_dump([p.as_dict() for p in profiles], default_flow_style=False,
                          sort_keys=False).rstrip("\n")


def _oserror_text(exc: OSError, path: Path) -> str:
    if exc.errno == errno.ENOSPC:
        return f"disk full while writing {path} (ENOSPC); free space or record elsewhere"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"cannot write {path}: permission denied; choose a writable path"
    if exc.errno == errno.ENOENT:
        return f"cannot write {path}: the folder {path.parent} does not exist; create it first"
    return f"cannot write {path}: {exc.strerror or exc}"


@dataclass
class _Topic:
    topic: str
    type_name: str
    channel_id: int
    qos_text: str
    type_hash: str
    count: int = 0


class McapBagFile:
    """One MCAP file with the rosbag2 layout, written synchronously.

    Parameters
    ----------
    path : str, Path or binary stream
        The ``.mcap`` file to create (overwritten if it exists), or an open
        binary stream (left open by :meth:`finish`).
    chunk_size : int
        Uncompressed bytes after which a chunk is closed.
    metadata_yaml : bool
        Also write ``metadata.yaml`` beside the file on :meth:`finish`
        (rosbag2's folder layout; needed only for multi-file playback).
    fsync : bool
        ``os.fsync`` on every :meth:`flush`, so a power loss keeps flushed chunks.

    Raises
    ------
    BagWriteError
        When the file cannot be created.
    """

    def __init__(self, path: str | os.PathLike, *, chunk_size: int = 256 * 1024,
                 metadata_yaml: bool = False, fsync: bool = True) -> None:
        from mcap.well_known import Profile
        from mcap.writer import CompressionType, Writer

        if chunk_size <= 0:
            raise ValueError(f"`chunk_size` must be positive, got {chunk_size!r}")
        self._owns = not hasattr(path, "write")
        if self._owns:
            self.path = Path(path)
            if self.path.is_fifo() or self.path.is_socket():
                # opening a FIFO blocks until a reader comes (the node's configure with it)
                raise BagWriteError(errno.EINVAL, f"cannot write {self.path}: it is a FIFO or a "
                                                  "socket, not a file; choose a file path")
            try:
                self._fh = open(self.path, "wb")
            except OSError as exc:
                raise BagWriteError(exc.errno, _oserror_text(exc, self.path)) from None
        else:  # an open binary stream (e.g. io.BytesIO): nothing to fsync or close
            self.path = Path(getattr(path, "name", "memory.mcap") or "memory.mcap")
            self._fh = path
            fsync = metadata_yaml = False
        # data-section CRC on too (DataEnd), so readers can check every byte before the summary
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                              enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile=Profile.ROS2, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._metadata_yaml = metadata_yaml
        self._fsync = fsync
        self.message_count = 0
        self.bytes_written = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.finished = False

    def add_channel(self, topic: str, type_name: str,
                    qos: tuple[QosProfile, ...] = (SENSOR_DATA_QOS,),
                    *, schema: str | None = None, type_hash_str: str | None = None,
                    qos_text: str | None = None) -> int:
        """Register `topic` with ROS type `type_name`; returns the channel id.

        `schema`, `type_hash_str` and `qos_text` (an ``offered_qos_profiles``
        string) default to the wheel's definition and hash and to `qos`.
        """
        if topic in self._topics:
            t = self._topics[topic]
            if t.type_name != type_name:
                raise ValueError(f"topic {topic!r} already has type {t.type_name}, "
                                 f"not {type_name}")
            return t.channel_id
        from mcap.well_known import MessageEncoding, SchemaEncoding
        if type_name not in self._schemas:
            text = schema_text(type_name) if schema is None else schema
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding=SchemaEncoding.ROS2, data=text.encode("utf-8"))
        h = type_hash(type_name) if type_hash_str is None else type_hash_str
        q = qos_yaml(tuple(qos)) if qos_text is None else qos_text
        cid = self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.CDR,
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": q, "topic_type_hash": h})
        self._topics[topic] = _Topic(topic, type_name, cid, q, h)
        return cid

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one serialized message to `topic` (registered with :meth:`add_channel`)."""
        t = self._topics[topic]
        self._writer.add_message(channel_id=t.channel_id, log_time=int(log_time_ns),
                                 data=data,
                                 publish_time=int(log_time_ns if publish_time_ns is None
                                                  else publish_time_ns),
                                 sequence=t.count)
        t.count += 1
        self.message_count += 1
        self.bytes_written += len(data)
        if self.start_ns is None or log_time_ns < self.start_ns:
            self.start_ns = int(log_time_ns)
        if self.end_ns is None or log_time_ns > self.end_ns:
            self.end_ns = int(log_time_ns)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record (string keys and values) now."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the current chunk and push everything to the disk."""
        self._writer.flush()
        if self._fsync:
            os.fsync(self._fh.fileno())

    def bag_metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping for the file as written so far."""
        start = self.start_ns or 0
        duration = (self.end_ns - start) if self.end_ns is not None else 0
        return {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.topic, "type": t.type_name,
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos_text,
                                    "type_description_hash": t.type_hash},
                 "message_count": t.count}
                for t in self._topics.values()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name,
                       "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration},
                       "message_count": self.message_count}],
            "custom_data": {},
            "ros_distro": "jazzy",
        }

    def finish(self) -> None:
        """Write the rosbag2 record, the summary and the footer, and close. Idempotent."""
        if self.finished:
            return
        self.finished = True
        try:
            info = self.bag_metadata()
            text = yaml.safe_dump({"rosbag2_bagfile_information": info},
                                  default_flow_style=False, sort_keys=False)
            self._writer.add_metadata("rosbag2", {"serialized_metadata": text})
            self._writer.finish()
            self._fh.flush()
            if self._fsync:
                os.fsync(self._fh.fileno())
            if self._metadata_yaml:
                side = self.path.with_name("metadata.yaml")
                tmp = side.with_suffix(".yaml.tmp")
                tmp.write_text(text, encoding="utf-8")
                tmp.replace(side)
        finally:
            if self._owns:
                try:
                    self._fh.close()
                except OSError:
                    pass

    def abort(self) -> None:
        """Close without a summary (the file stays readable up to its last chunk)."""
        self.finished = True
        if self._owns:
            try:
                self._fh.close()
            except OSError:
                pass


@dataclass
class WriterStatus:
    """What the writer thread has done; safe to read from any thread.

    ``level`` is 0 (OK), 1 (WARN) or 2 (ERROR), as in diagnostic_msgs.
    """

    level: int = 0
    message: str = "recording"
    path: str = ""
    queued: int = 0
    written: int = 0
    dropped: int = 0
    chunks_flushed: int = 0
    flushed_messages: int = 0
    bytes_written: int = 0
    finished: bool = False
    error: str | None = None
    extra: dict = field(default_factory=dict)


# Handler: (bag, *args) -> None, run on the writer thread for one queued item.
Handler = Callable[..., None]


class ThreadedBagWriter:
    """A :class:`McapBagFile` behind a queue and a writer thread.

    Items are tuples ``(handler, *args)``; the thread calls ``handler(bag, *args)``.
    :meth:`submit` never blocks and never raises on I/O problems: after an I/O
    error the writer stops, later items are counted as dropped, and
    :attr:`status` says what happened. :meth:`finish` (also run at interpreter
    exit, and by the context manager) drains the queue and completes the file.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file.
    flush_interval_s : float
        Longest time between chunk closes (bounds what a SIGKILL can lose).
    max_pending : int
        Queue length beyond which new items are dropped (and counted) rather
        than letting memory grow without bound when the disk stalls.
    setup : callable, optional
        ``setup(bag)`` run once on the writer thread after the file is created
        (register channels, write the first metadata).
    **file_options
        Passed to :class:`McapBagFile`.
    """

    def __init__(self, path: str | os.PathLike, *, flush_interval_s: float = 0.5,
                 max_pending: int = 2_000_000, setup: Callable | None = None,
                 **file_options: Any) -> None:
        if not (flush_interval_s > 0):
            raise ValueError(f"`flush_interval_s` must be positive, got {flush_interval_s!r}")
        self.path = Path(path)
        self.status = WriterStatus(path=str(self.path))
        self._queue: collections.deque = collections.deque()
        self._max_pending = int(max_pending)
        self._wake = threading.Event()
        self._stop = False
        self._done = threading.Event()
        self._flush_interval_s = float(flush_interval_s)
        self._submitted = 0
        self._dropped = 0
        self._finish_lock = threading.Lock()
        self.bag: McapBagFile | None = None
        try:
            self.bag = McapBagFile(self.path, **file_options)
            if setup is not None:
                setup(self.bag)
        except BagWriteError as exc:
            self._fail(str(exc.strerror or exc))
        except OSError as exc:
            self._fail(_oserror_text(exc, self.path))
        self._thread = threading.Thread(target=self._run, name=f"bag-writer:{self.path.name}",
                                        daemon=True)
        self._thread.start()
        _LIVE.add(self)

    # -- caller side (any thread; the hot path) ------------------------------------------
    def submit(self, item: tuple) -> bool:
        """Queue one item; False when it was dropped (writer failed or queue full)."""
        if self.bag is None or self.status.level == 2 or self._stop:
            self._dropped += 1
            return False
        if len(self._queue) >= self._max_pending:
            self._dropped += 1
            return False
        self._queue.append(item)
        self._submitted += 1
        return True

    def wake(self) -> None:
        """Ask the writer thread to drain now (otherwise it wakes every few ms)."""
        self._wake.set()

    def snapshot(self) -> WriterStatus:
        """A copy of the status with the queue figures filled in."""
        s = self.status
        return WriterStatus(level=s.level, message=s.message, path=s.path,
                            queued=len(self._queue), written=s.written,
                            dropped=self._dropped, chunks_flushed=s.chunks_flushed,
                            flushed_messages=s.flushed_messages, bytes_written=s.bytes_written,
                            finished=s.finished, error=s.error, extra=dict(s.extra))

    # -- writer thread -------------------------------------------------------------------
    def _fail(self, text: str) -> None:
        self.status.level = 2
        self.status.error = text
        self.status.message = f"recording stopped: {text}"
        if self.bag is not None:
            self.bag.abort()

    def _drain(self) -> int:
        bag = self.bag
        q = self._queue
        n = 0
        while q:
            item = q.popleft()
            if self.status.level == 2:
                self._dropped += 1
                continue
            try:
                item[0](bag, *item[1:])
                n += 1
            except OSError as exc:
                self._fail(_oserror_text(exc, self.path))
            except Exception as exc:  # a bad item must not kill the writer
                self.status.level = max(self.status.level, 1)
                self.status.extra["bad_items"] = self.status.extra.get("bad_items", 0) + 1
                self.status.message = f"skipped an item that could not be written: {exc!r}"
        self.status.written += n
        if bag is not None:
            self.status.bytes_written = bag.bytes_written
        return n

    def _flush(self) -> None:
        if self.bag is None or self.status.level == 2:
            return
        try:
            self.bag.flush()
            self.status.chunks_flushed += 1
            self.status.flushed_messages = self.bag.message_count
        except OSError as exc:
            self._fail(_oserror_text(exc, self.path))

    def _run(self) -> None:
        name_this_thread()
        last_flush = time.monotonic()
        dirty = False
        try:
            while True:
                self._wake.wait(0.005)
                self._wake.clear()
                if self._drain():
                    dirty = True
                now = time.monotonic()
                if dirty and now - last_flush >= self._flush_interval_s:
                    self._flush()
                    last_flush, dirty = now, False
                if self._stop and not self._queue:
                    break
            self._drain()
            if self.bag is not None and self.status.level < 2:
                try:
                    self.bag.finish()
                    self.status.flushed_messages = self.bag.message_count
                except OSError as exc:
                    self._fail(_oserror_text(exc, self.path))
        finally:
            self.status.dropped = self._dropped
            self.status.finished = True
            if self.status.level < 2:
                self.status.message = (f"finished: {self.status.written} items in {self.path}"
                                       + (f", {self._dropped} dropped" if self._dropped else ""))
            self._done.set()

    # -- lifetime -------------------------------------------------------------------------
    def finish(self, timeout_s: float | None = 30.0) -> WriterStatus:
        """Drain the queue, complete the file and stop the thread. Idempotent."""
        with self._finish_lock:
            self._stop = True
            self._wake.set()
            if threading.current_thread() is not self._thread:
                self._done.wait(timeout_s)
            _LIVE.discard(self)
        return self.snapshot()

    close = finish

    def __enter__(self) -> "ThreadedBagWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.finish()


_LIVE: "weakref.WeakSet[ThreadedBagWriter]" = weakref.WeakSet()


@atexit.register
def _finish_all() -> None:
    # Normal exit, sys.exit from a SIGTERM handler, or an unhandled KeyboardInterrupt:
    # complete every open bag so it gets its summary and rosbag2 record.
    for w in list(_LIVE):
        try:
            w.finish(timeout_s=10.0)
        except Exception:
            pass
