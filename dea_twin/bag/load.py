"""One loader for the twin's bags: scan, metadata record, topics, cut-short note, applied inputs.

Replay (:func:`dea_twin.bag.replay.load_run`), the offline observer
(:func:`dea_twin.observer.offline.read_bag`) and calibration from bags read a run
through :func:`load_twin_bag`; each then decodes the topics it needs from
``TwinBag.scan.messages``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

from . import contract as C
from .cdr import CdrError
from .reader import ScanResult, scan

__all__ = ["TwinBag", "load_twin_bag"]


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
