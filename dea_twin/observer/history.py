"""The bounded history that lets the filter take late and out-of-order measurements.

The filter processes measurements in the order of their stamps. Each one it has
taken is kept as an :class:`Entry` with a :class:`Checkpoint` of the filter
right after it, sorted by the key ``(step, seq)`` (``seq`` = arrival number, so
two measurements of one step keep their arrival order). A measurement whose key
is older than the newest entry is handled by restoring the checkpoint just
before its place, processing it, and re-processing every later entry in key
order: the filter then holds exactly what it would hold had the measurements
arrived in stamp order.

The bound: at most `max_entries` entries, and entries more than
`max_latency_steps` steps older than the newest are folded into the base
checkpoint. A measurement older than the base checkpoint is refused
(``too_old``). So any measurement up to `max_latency_steps` steps older than
the newest stamp taken is accepted while the history holds fewer than
`max_entries` measurements over that span.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Checkpoint", "Entry", "History"]


@dataclass
class Checkpoint:
    """The whole filter at step `k`: mean, covariance, integrator state and the stream monitors."""

    k: int
    x: np.ndarray            # (n,) mean of the augmented state
    C: np.ndarray            # (n, n) covariance
    full: np.ndarray         # (13,) FixedStepDP5.get_full_state()
    last_z: float            # last measured value taken (stuck-sensor monitor), NaN if none
    run: int                 # how many measurements in a row repeated it exactly
    gated_run: int           # consecutive stamps whose measurements were gated
    gated_stamp_ns: int | None = None   # the stamp of the last gated one, None after a take


@dataclass
class Entry:
    """One measurement in the history and what the filter made of it."""

    k: int
    seq: int
    stamp_ns: int
    z: float
    status: str = ""
    innovation: float = float("nan")
    variance: float = float("nan")
    nis: float = float("nan")
    cp: Checkpoint | None = None
    kind: str = "stretch"     # what z measures: "stretch" (-) or "capacitance" (F)

    @property
    def key(self) -> tuple[int, int]:
        return (self.k, self.seq)


@dataclass
class History:
    """Entries sorted by (step, seq) on top of a base checkpoint."""

    base: Checkpoint
    max_entries: int
    max_latency_steps: int
    entries: list[Entry] = field(default_factory=list)
    _keys: list[tuple[int, int]] = field(default_factory=list)
    _seen: dict[tuple[int, int], int] = field(default_factory=dict)  # (stamp, z bits) -> count

    @property
    def head(self) -> Checkpoint:
        """The checkpoint after the newest entry (the filter's current state)."""
        return self.entries[-1].cp if self.entries else self.base

    def position(self, key: tuple[int, int]) -> int:
        return bisect.bisect_left(self._keys, key)

    def checkpoint_before(self, pos: int) -> Checkpoint:
        return self.entries[pos - 1].cp if pos > 0 else self.base

    def insert(self, pos: int, e: Entry) -> None:
        self.entries.insert(pos, e)
        self._keys.insert(pos, e.key)
        sk = _seen_key(e.stamp_ns, e.z)
        self._seen[sk] = self._seen.get(sk, 0) + 1

    def is_duplicate(self, stamp_ns: int, z: float) -> bool:
        """True when a measurement with this stamp and bit-identical value is in the history."""
        return _seen_key(stamp_ns, z) in self._seen

    def fold(self) -> list[Entry]:
        """Drop entries beyond the bounds into the base checkpoint; returns the dropped ones."""
        out = []
        if not self.entries:
            return out
        newest = self.entries[-1].k
        while self.entries and (len(self.entries) > self.max_entries
                                or self.entries[0].k < newest - self.max_latency_steps):
            e = self.entries.pop(0)
            self._keys.pop(0)
            sk = _seen_key(e.stamp_ns, e.z)
            c = self._seen.get(sk, 0) - 1
            if c > 0:
                self._seen[sk] = c
            else:
                self._seen.pop(sk, None)
            self.base = e.cp
            out.append(e)
        return out

    def last_checkpoint_at_or_before(self, step: int) -> tuple[int, Checkpoint] | None:
        """(position, checkpoint) of the newest checkpoint with k <= `step`, or None."""
        pos = bisect.bisect_right(self._keys, (step, float("inf")))
        # entries[:pos] have k <= step; their last checkpoint is at k <= step
        if pos > 0:
            return pos, self.entries[pos - 1].cp
        if self.base.k <= step:
            return 0, self.base
        return None


def _seen_key(stamp_ns: int, z: float) -> tuple[int, int]:
    return (int(stamp_ns), int(np.float64(z).view(np.int64)))
