"""Reading bags without rclpy: a tolerant sequential scan, ``bag info`` and recovery.

The scan reads records in file order with ``mcap``'s stream reader, so it works
on complete files and on files cut short by a kill or a full disk alike: it
keeps every record up to the last complete chunk and reports where and why it
stopped. Non-MCAP input raises :class:`BagReadError` with a clear message.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import yaml

__all__ = ["BagReadError", "ChannelInfo", "ScanResult", "scan", "info_dict", "format_info",
           "recover"]


class BagReadError(ValueError):
    """The file cannot be read as a bag (missing, not MCAP, or nothing usable in it)."""


@dataclass
class ChannelInfo:
    id: int
    topic: str
    type_name: str
    schema_encoding: str
    schema_text: str
    message_encoding: str
    metadata: dict
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


@dataclass
class ScanResult:
    """What a scan found. ``complete`` is True when the footer was reached."""

    path: Path
    size_bytes: int
    profile: str = ""
    library: str = ""
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    metadata: list[tuple[str, dict]] = field(default_factory=list)
    complete: bool = False
    error: str | None = None
    stop_offset: int | None = None
    messages: dict[str, list] = field(default_factory=dict)   # topic -> [(log_ns, pub_ns, data)]

    @property
    def message_count(self) -> int:
        return sum(c.count for c in self.channels.values())

    def metadata_record(self, name: str) -> dict | None:
        """The first metadata record called `name`, or None."""
        for n, d in self.metadata:
            if n == name:
                return d
        return None

    def topic(self, name: str) -> ChannelInfo | None:
        for c in self.channels.values():
            if c.topic == name:
                return c
        return None

    def topics_of_type(self, type_name: str) -> list[str]:
        return [c.topic for c in self.channels.values() if c.type_name == type_name]


class _Counter:
    """A file wrapper that knows how far the reader got."""

    def __init__(self, fh) -> None:
        self.fh = fh
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        b = self.fh.read(n)
        self.pos += len(b)
        return b

    def readinto(self, buf) -> int:
        n = self.fh.readinto(buf)
        self.pos += n or 0
        return n


def scan(path: str | os.PathLike, *, keep_topics: Iterable[str] | None = None,
         keep_all: bool = False,
         on_record: Callable[[str, Any], None] | None = None) -> ScanResult:
    """Read a bag in file order, tolerating a truncated or damaged tail.

    Parameters
    ----------
    path : str, Path or binary stream
    keep_topics : iterable of str, optional
        Keep the raw messages of these topics in ``result.messages``.
    keep_all : bool
        Keep the messages of every topic.
    on_record : callable, optional
        ``on_record(kind, record)`` for each schema/channel/message/metadata record
        (kind is "schema", "channel", "message" or "metadata"), in file order.

    Raises
    ------
    BagReadError
        The file does not exist, cannot be opened, or is not an MCAP file.
    """
    if hasattr(path, "read"):  # an open binary stream, read from its current position
        return _scan_stream(path, Path(getattr(path, "name", "<stream>") or "<stream>"),
                            keep_topics, keep_all, on_record, close=False)
    p = Path(path)
    try:
        fh = open(p, "rb")
    except FileNotFoundError:
        raise BagReadError(f"`BAG` {str(p)!r} does not exist") from None
    except IsADirectoryError:
        mcaps = sorted(p.glob("*.mcap"))
        hint = f"; did you mean {str(mcaps[0])!r}?" if mcaps else ""
        raise BagReadError(f"`BAG` {str(p)!r} is a folder, give the .mcap file{hint}") from None
    except OSError as exc:
        raise BagReadError(f"cannot open `BAG` {str(p)!r}: {exc.strerror}") from None
    return _scan_stream(fh, p, keep_topics, keep_all, on_record, close=True)


def _scan_stream(fh, p: Path, keep_topics, keep_all, on_record, *, close: bool) -> ScanResult:
    from mcap.exceptions import InvalidMagic
    from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    keep = set(keep_topics or ())
    try:
        size = os.fstat(fh.fileno()).st_size
    except (AttributeError, OSError, ValueError):
        pos = fh.tell()
        size = fh.seek(0, 2) - pos
        fh.seek(pos)
    res = ScanResult(path=p, size_bytes=size)
    schemas: dict[int, Any] = {}
    counter = _Counter(fh)
    n_records = 0
    try:
        reader = StreamReader(counter, validate_crcs=True, record_size_limit=1 << 31)
        for rec in reader.records:
            n_records += 1
            if isinstance(rec, Message):
                ch = res.channels.get(rec.channel_id)
                if ch is None:
                    continue
                ch.count += 1
                t = rec.log_time
                if ch.first_ns is None or t < ch.first_ns:
                    ch.first_ns = t
                if ch.last_ns is None or t > ch.last_ns:
                    ch.last_ns = t
                if keep_all or ch.topic in keep:
                    res.messages.setdefault(ch.topic, []).append(
                        (rec.log_time, rec.publish_time, rec.data))
                if on_record is not None:
                    on_record("message", (ch, rec))
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
                if on_record is not None:
                    on_record("schema", rec)
            elif isinstance(rec, Channel):
                if rec.id in res.channels:
                    continue  # repeated in the summary section
                s = schemas.get(rec.schema_id)
                ch = ChannelInfo(rec.id, rec.topic, s.name if s else "",
                                 s.encoding if s else "",
                                 s.data.decode("utf-8", "replace") if s else "",
                                 rec.message_encoding, dict(rec.metadata))
                res.channels[rec.id] = ch
                if on_record is not None:
                    on_record("channel", ch)
            elif isinstance(rec, Metadata):
                res.metadata.append((rec.name, dict(rec.metadata)))
                if on_record is not None:
                    on_record("metadata", rec)
            elif isinstance(rec, Header):
                res.profile, res.library = rec.profile, rec.library
            elif isinstance(rec, Footer):
                res.complete = True
    except InvalidMagic:
        if n_records == 0:
            raise BagReadError(f"`BAG` {str(p)!r} is not an MCAP file (it does not start "
                               "with the MCAP magic bytes)") from None
        res.complete = False  # the closing magic is missing or damaged
        res.error = "the file is cut short (bad or missing magic at the end)"
    except Exception as exc:  # truncated or damaged: keep what came before
        if n_records == 0:
            if counter.pos < 8:
                raise BagReadError(f"`BAG` {str(p)!r} is not an MCAP file (too short: "
                                   f"{res.size_bytes} bytes)") from None
            raise BagReadError(f"`BAG` {str(p)!r} is not a readable MCAP file: "
                               f"{_describe(exc)} before its header record") from None
        res.complete = False
        res.error = _describe(exc)
    finally:
        if close:
            fh.close()
    if not res.complete:
        res.stop_offset = counter.pos
        if res.error is None:
            res.error = "the file ends without a footer"
    return res


def _describe(exc: Exception) -> str:
    name = type(exc).__name__
    text = str(exc)
    if name in ("EndOfFile", "EOFError") or "unpack requires" in text or not text:
        return f"the file is cut short ({name})"
    return f"damaged data ({name}: {text})"


# --- info ---------------------------------------------------------------------------------
def info_dict(res: ScanResult) -> dict[str, Any]:
    """Machine-readable summary of a scan (what ``dea-twin bag info --json`` prints)."""
    firsts = [c.first_ns for c in res.channels.values() if c.first_ns is not None]
    lasts = [c.last_ns for c in res.channels.values() if c.last_ns is not None]
    start = min(firsts) if firsts else None
    end = max(lasts) if lasts else None
    run = res.metadata_record("dea_twin")
    run_info = None
    if run is not None:
        run_info = {k: v for k, v in run.items()
                    if k not in ("resolved_params", "params_packed", "bank", "actuators")}
        try:
            run_info["resolved_params"] = json.loads(run.get("resolved_params", "null"))
        except json.JSONDecodeError:
            run_info["resolved_params"] = None
        if "actuators" in run:   # a bank: the names, and each actuator's parameters
            try:
                run_info["actuators"] = list(json.loads(run["actuators"]))
                run_info["bank"] = [{"name": m["name"], "params": m["resolved_params"]["params"]}
                                    for m in json.loads(run.get("bank", "[]"))]
            except (json.JSONDecodeError, KeyError, TypeError):
                run_info["actuators"], run_info["bank"] = None, None
    return {
        "path": str(res.path),
        "size_bytes": res.size_bytes,
        "profile": res.profile,
        "library": res.library,
        "complete": res.complete,
        "error": res.error,
        "stop_offset": res.stop_offset,
        "start_ns": start,
        "end_ns": end,
        "duration_ns": (end - start) if start is not None else 0,
        "message_count": res.message_count,
        "topics": [{"topic": c.topic, "type": c.type_name, "count": c.count,
                    "serialization_format": c.message_encoding,
                    "schema_encoding": c.schema_encoding,
                    "type_hash": c.metadata.get("topic_type_hash", "")}
                   for c in res.channels.values()],
        "metadata_records": [n for n, _ in res.metadata],
        "run": run_info,
    }


def _fmt_time(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    import datetime as _dt
    d = _dt.datetime.fromtimestamp(t_ns / 1e9, tz=_dt.timezone.utc)
    return f"{d:%b %d %Y %H:%M:%S}.{(t_ns % 1_000_000_000) // 1_000_000:03d} UTC ({t_ns / 1e9:.9f})"


def _fmt_size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return str(n)


def format_info(d: dict[str, Any]) -> str:
    """Text in the style of ``ros2 bag info``."""
    lines = [
        f"Files:             {d['path']}",
        f"Bag size:          {_fmt_size(d['size_bytes'])}",
        f"Storage id:        mcap (profile {d['profile'] or '-'}, written by {d['library'] or '-'})",
        f"Duration:          {d['duration_ns'] / 1e9:.9f}s",
        f"Start:             {_fmt_time(d['start_ns'])}",
        f"End:               {_fmt_time(d['end_ns'])}",
        f"Messages:          {d['message_count']}",
    ]
    if d["complete"]:
        lines.append("Complete:          yes")
    else:
        lines.append(f"Complete:          NO: {d['error']} at byte {d['stop_offset']}; read up to "
                     "the last complete chunk (`dea-twin bag recover IN OUT` rewrites it)")
    width = max((len(t["topic"]) for t in d["topics"]), default=0)
    tw = max((len(t["type"]) for t in d["topics"]), default=0)
    for i, t in enumerate(d["topics"]):
        head = "Topic information: " if i == 0 else " " * 19
        lines.append(f"{head}Topic: {t['topic']:<{width}} | Type: {t['type']:<{tw}} | "
                     f"Count: {t['count']} | Serialization Format: {t['serialization_format']}")
    if not d["topics"]:
        lines.append("Topic information: (none)")
    run = d.get("run")
    if run:
        lines.append("Twin run:")
        for key in ("package_version", "preset", "dt_s_decimal", "dt_ns", "epoch_ns",
                    "start_wall_ns"):
            if key in run:
                lines.append(f"  {key:18s} {run[key] or '-'}")
        params = (run.get("resolved_params") or {}).get("params") or {}
        if "actuators" in run:
            names = run["actuators"]
            lines.append(f"  {'actuators':18s} " + (f"{len(names)}: {', '.join(names)}" if names
                                                     else "(unreadable)"))
        if params:
            lines.append("  parameters:" if "actuators" not in run else
                         "  parameters (the bank's base set):")
            for k, v in params.items():
                lines.append(f"    {k:24s} {v}")
        for m in run.get("bank") or ():
            own = {k: v for k, v in m["params"].items() if params.get(k) != v}
            lines.append(f"  actuator {m['name']}: "
                         + (", ".join(f"{k} = {v}" for k, v in own.items()) if own
                            else "the base set"))
    return "\n".join(lines)


# --- recover ------------------------------------------------------------------------------
def recover(src: str | os.PathLike, dst: str | os.PathLike) -> tuple[ScanResult, int]:
    """Rewrite the readable part of `src` into a complete bag `dst`.

    Returns the scan of `src` and the number of messages written. The
    ``rosbag2`` record is regenerated from what was recovered; other metadata
    records are copied.
    """
    from .writer import McapBagFile
    s, d = Path(src), Path(dst)
    if s.exists() and d.exists() and s.resolve() == d.resolve():
        raise BagReadError("`OUT` must differ from `IN` (recovery never overwrites its input)")
    first = scan(s)  # validates the input before anything is created
    out = McapBagFile(d)
    written = 0
    ids: dict[int, str] = {}

    def on_record(kind: str, rec: Any) -> None:
        nonlocal written
        if kind == "channel":
            ids[rec.id] = rec.topic
            out.add_channel(rec.topic, rec.type_name, schema=rec.schema_text,
                            type_hash_str=rec.metadata.get("topic_type_hash", ""),
                            qos_text=rec.metadata.get("offered_qos_profiles", "[]"))
        elif kind == "message":
            ch, m = rec
            out.write(ch.topic, m.data, m.log_time, m.publish_time)
            written += 1
        elif kind == "metadata" and rec.name != "rosbag2":
            out.add_metadata(rec.name, rec.metadata)

    try:
        scan(s, on_record=on_record)
        out.finish()
    except BaseException:
        out.abort()
        raise
    return first, written


def read_rosbag2_record(res: ScanResult) -> dict | None:
    """The parsed ``serialized_metadata`` of the ``rosbag2`` record, or None."""
    rec = res.metadata_record("rosbag2")
    if rec is None or "serialized_metadata" not in rec:
        return None
    return yaml.safe_load(rec["serialized_metadata"])
