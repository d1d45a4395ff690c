"""One loader for the twin's bags: scan, metadata record, topics, cut-short note, applied inputs.

Replay (:func:`dea_twin.bag.replay.load_run`), the offline observer
(:func:`dea_twin.observer.offline.read_bag`) and calibration from bags read a run
through :func:`load_twin_bag`, which needs the twin's metadata record; each then
decodes the topics it needs from ``TwinBag.scan.messages``. The views
(:mod:`dea_twin.viz.bagview`) read any bag with the topics they know, the twin's or
another recorder's, through :func:`scan_bag`: one scan that keeps the messages of the
types asked for, what the metadata record says when there is one, and the applied
inputs decoded leniently (an unreadable message is left out). Both read a bag cut
short (a kill, a full disk) up to its last complete chunk and say so.
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from . import cdr
from . import contract as C
from .cdr import CdrError
from .reader import BagReadError, ScanResult, scan

__all__ = ["TwinBag", "load_twin_bag", "BagScan", "scan_bag"]


@dataclass
class TwinBag:
    """A twin bag, scanned: its metadata, topics, applied inputs and the kept messages."""

    path: str
    scan: ScanResult              # ``messages`` holds the kept topics (see load_twin_bag)
    meta: C.RunMetadata
    applied_topic: str
    state_topic: str
    applied: list[C.AppliedRecord]   # in file order (replay sorts them by step)
    notes: list[str] = field(default_factory=list)


def _topic(first: ScanResult, recorded: str | None, type_name: str, default: str, what: str,
           error: type[Exception]) -> str:
    """The recorded topic of a role, else the only topic of its type (or the one with the
    role's default name or leaf), else the default name."""
    if recorded:
        return recorded
    topics = first.topics_of_type(type_name)
    if len(topics) == 1:
        return topics[0]
    if not topics or default in topics:
        return default
    leaf = [t for t in topics if t.endswith(default)]
    if len(leaf) == 1:
        return leaf[0]
    raise error(f"cannot tell the {what} topic: {len(topics)} topics of type {type_name} and no "
                "topic map in the dea_twin record")


def load_twin_bag(path, *,
                  keep: Sequence[str] | Callable[[ScanResult, C.RunMetadata], Sequence[str]] = (),
                  error: type[Exception] = ValueError,
                  needs: str = "", goal: str = "read", doing: str = "using") -> TwinBag:
    """Scan `path` twice (the metadata first, then the messages of the topics needed).

    Parameters
    ----------
    keep : sequence of str, or callable
        Topics kept besides the applied-input and state topics, or a function of the
        first scan (metadata and channels, no messages) and the parsed metadata that
        names them.
    error : exception class
        Raised (with a one-line message naming the bag) for what cannot be read.
    needs : str
        Why the metadata record is needed, for the message when it is missing (e.g.
        "so it cannot be replayed").
    goal : str
        What the caller does, for the message on a bag cut before its metadata.
    doing : str
        Verb of the note on a cut-short bag ("replaying", "using").
    """
    first = scan(path)
    rec = first.metadata_record(C.METADATA_NAME)
    if rec is None:
        if not first.complete:
            raise error(f"{path}: {first.error} before its `dea_twin` metadata record, so there is "
                        f"nothing to {goal}; `dea-twin bag info {path}` shows what is readable")
        raise error(f"{path}: no `dea_twin` metadata record; this bag was not written by the "
                    f"twin's recorder{', ' + needs if needs else ''}")
    try:
        meta = C.parse_run_metadata(rec)
    except ValueError as exc:
        raise error(f"{path}: {exc}") from None
    applied_topic = _topic(first, meta.topics.get("applied_input"), C.APPLIED_TYPE, C.APPLIED_TOPIC,
                           "applied-input", error)
    state_topic = _topic(first, meta.topics.get("state"), C.STATE_TYPE, C.STATE_TOPIC, "state",
                         error)
    more = keep(first, meta) if callable(keep) else keep
    res = scan(path, keep_topics=(applied_topic, state_topic, *more))
    notes = []
    if not res.complete:
        notes.append(f"bag is incomplete ({res.error}); {doing} the part up to the last "
                     "complete chunk")
    try:
        applied = [r for m in res.messages.get(applied_topic, []) for r in C.decode_applied(m[2])]
    except CdrError as exc:
        raise error(f"{path}: bad applied-input message on {applied_topic}: {exc}") from None
    return TwinBag(str(path), res, meta, applied_topic, state_topic, applied, notes)


# --- any bag, leniently: what the views read ---------------------------------------------------
@dataclass
class BagScan:
    """One lenient scan of a bag (:func:`scan_bag`).

    Attributes
    ----------
    path : Path
    scan : ScanResult
        Channels, metadata records, and whether (and where) the file is cut short.
    messages : dict
        Topic -> [(log time ns, CDR bytes)] in file order, for the topics of the types
        asked for.
    types : dict
        Topic -> message type of every channel.
    run : dict
        The ``dea_twin`` metadata record as recorded ({} when the bag has none).
    topics : dict
        Its topic map (role -> topic); {} when absent or unreadable.
    cache : dict
        What readers decode once per scan and share (keyed by what they decode).
    """

    path: Path
    scan: ScanResult
    messages: dict
    types: dict
    run: dict
    topics: dict
    cache: dict = field(default_factory=dict, repr=False)

    @property
    def complete(self) -> bool:
        return self.scan.complete

    @property
    def cut(self) -> str:
        """Where a bag cut short stops ("" for a complete one)."""
        if self.scan.complete:
            return ""
        return f"{str(self.path)!r} is incomplete ({self.scan.error} at byte {self.scan.stop_offset})"

    def clock(self) -> tuple[int, int] | None:
        """(epoch_ns, dt_ns) of the run when its record gives a usable pair, else None."""
        try:
            epoch_ns, dt_ns = int(self.run["epoch_ns"]), int(self.run["dt_ns"])
        except (KeyError, ValueError, TypeError):
            return None
        return (epoch_ns, dt_ns) if dt_ns > 0 else None

    def actuators(self) -> list[str] | None:
        """The bank's actuators as the record lists them, or None (none listed, or unreadable)."""
        try:
            listed = json.loads(self.run["actuators"]) if self.run.get("actuators") else None
        except (json.JSONDecodeError, TypeError):
            return None
        ok = isinstance(listed, list) and listed and all(isinstance(n, str) for n in listed)
        return listed if ok else None

    def drive_spec(self) -> str | None:
        """The waveform spec of the drive, if the bag records one (a ``dea_twin_drive``
        record's ``waveform``, or ``x_waveform``/``x_drive``/``waveform`` of the run's)."""
        for name, rec in self.scan.metadata:
            if name == "dea_twin_drive" and rec.get("waveform"):
                return str(rec["waveform"])
        for key in ("x_waveform", "x_drive", "waveform"):
            v = self.run.get(key)
            if v:
                try:
                    v = json.loads(v) if v.startswith('"') else v
                except json.JSONDecodeError:
                    pass
                return str(v)
        return None

    def applied_rows(self, topic: str, actuator: int | None = None) -> list[tuple[int, float]]:
        """(step, voltage_V) rows on applied-input `topic`, in recorded order (decoded once).

        `actuator` None: a single twin's rows, in the contract's layout or bare rows of 3
        (step, voltage, cause); else that bank actuator's rows. Messages that do not decode
        are left out.
        """
        key = ("applied", topic, actuator is None)
        if key not in self.cache:
            rows = []
            for _, data in self.messages.get(topic, []):
                rows += (_lenient_rows(data) if actuator is None else _bank_rows(data))
            self.cache[key] = rows
        rows = self.cache[key]
        if actuator is None:
            return rows
        return [(k, v) for k, i, v in rows if i == actuator]


def _lenient_rows(data: bytes) -> list[tuple[int, float]]:
    try:
        return [(r.step, r.voltage_V) for r in C.decode_applied(data)]
    except (CdrError, struct.error, ValueError):
        pass
    try:
        _, _, vals = cdr.decode_float64_multi_array(data)
    except (CdrError, struct.error, ValueError, UnicodeDecodeError):
        return []
    if len(vals) % 3:
        return []
    return [(int(vals[i]), float(vals[i + 1])) for i in range(0, len(vals), 3)
            if math.isfinite(vals[i]) and vals[i] >= 0 and math.isfinite(vals[i + 1])]


def _bank_rows(data: bytes) -> list[tuple[int, int, float]]:
    try:
        return [(r.step, r.actuator, r.voltage_V) for r in C.decode_applied(data)]
    except (CdrError, struct.error, ValueError):
        return []


def scan_bag(path, *, types: Iterable[str], error: type[Exception] = ValueError,
             arg: str = "BAG") -> BagScan:
    """Scan `path` once, keeping the messages of `types` on every topic (see :class:`BagScan`).

    A bag cut short gives what was written up to its last complete chunk
    (:attr:`BagScan.cut` says where). Raises `error` (one line) for a file that cannot
    be read as a bag; an empty file is said to be empty, naming it as argument `arg`.
    """
    path = Path(path)
    types = frozenset(types)
    msgs: dict[str, list] = {}

    def on_record(kind, rec) -> None:
        if kind == "message":
            ch, m = rec
            if ch.type_name in types:
                lst = msgs.get(ch.topic)
                if lst is None:
                    lst = msgs[ch.topic] = []
                lst.append((m.log_time, m.data))

    try:
        res = scan(path, on_record=on_record)
    except BagReadError as exc:
        text = str(exc)
        try:
            empty = path.is_file() and path.stat().st_size == 0
        except OSError:
            empty = False
        if empty:
            text = f"`{arg}` {str(path)!r} is empty (0 bytes): nothing was recorded in it"
        raise error(text) from None
    run = res.metadata_record(C.METADATA_NAME) or {}
    try:
        named = json.loads(run.get("topics", "{}")) if run else {}
    except (json.JSONDecodeError, TypeError):
        named = {}
    return BagScan(path, res, msgs, {c.topic: c.type_name for c in res.channels.values()}, run,
                   named if isinstance(named, dict) else {})
