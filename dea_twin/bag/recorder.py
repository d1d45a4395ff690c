"""The recorder the node calls from its sink interface.

Every ``record_*`` method only appends a tuple to a deque (measured cost in
``bench/bench_bag.py``); a background thread encodes what needs encoding and
writes the MCAP file. No method raises because of I/O: an unwritable path or a
full disk shows up in :meth:`Recorder.status` (level ERROR, a message saying
why) and the later records are counted as dropped, so the twin keeps running.

Typical use in the node::

    rec = Recorder(path, command_topic=node.resolve_topic_name("voltage_cmd"), ...)
    rec.record_metadata(resolved, dt_ns=dt_ns, epoch_ns=epoch, start_wall_ns=time.time_ns())
    rec.record_applied(0, u0, "start")             # the first step
    rec.record_applied(k, u0, "reset")             # after every reset
    ...                                            # from the sink callbacks:
    rec.record_command(raw_cdr, recv_ns)           # voltage_cmd as received
    rec.record_applied(k, u, "command")            # whenever the held voltage changes
    rec.record_state(state_cdr, stamp_ns)          # every published state
    rec.record_diagnostics(diag_cdr, t_ns)         # every /diagnostics message
    values = rec.diagnostic_values()               # KeyValue pairs for /diagnostics
    rec.close()                                    # on shutdown (also run at exit)
"""
from __future__ import annotations

import os
import time
from typing import Any, Mapping, Sequence

from . import contract as C
from .writer import RELIABLE_QOS, SENSOR_DATA_QOS, QosProfile, ThreadedBagWriter, WriterStatus

__all__ = ["TopicRecorder", "Recorder"]


def _write_raw(bag, topic: str, data: bytes, log_ns: int, pub_ns: int) -> None:
    bag.write(topic, data, log_ns, pub_ns)


def _add_channel(bag, topic: str, type_name: str, qos: tuple) -> None:
    bag.add_channel(topic, type_name, qos)


def _write_any(bag, topic: str, type_name: str, data: bytes, log_ns: int, pub_ns: int,
               qos: QosProfile) -> None:
    bag.add_channel(topic, type_name, (qos,))
    bag.write(topic, data, log_ns, pub_ns)


def _write_metadata(bag, name: str, record: dict) -> None:
    bag.add_metadata(name, record)
    bag.flush()  # replay needs this record: get it to disk before anything is lost


class TopicRecorder:
    """Record arbitrary topics (CDR) into an MCAP file, off the caller's thread.

    The channel of a topic is created on its first message. Used by
    ``dea-twin record``; :class:`Recorder` adds the twin's channels and records.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file to create.
    flush_interval_s, metadata_yaml, max_pending, chunk_size, fsync
        See :class:`Recorder`.
    """

    def __init__(self, path: str | os.PathLike, *, flush_interval_s: float = 0.5,
                 metadata_yaml: bool = False, max_pending: int = 2_000_000,
                 chunk_size: int = 256 * 1024, fsync: bool = True, _setup=None) -> None:
        self._w = ThreadedBagWriter(path, flush_interval_s=flush_interval_s,
                                    max_pending=max_pending, setup=_setup,
                                    metadata_yaml=metadata_yaml, chunk_size=chunk_size,
                                    fsync=fsync)
        self.path = self._w.path
        self.topics: dict[str, str] = {}
        self.rejected = 0

    def add_topic(self, topic: str, type_name: str,
                  qos: Sequence[QosProfile] = (RELIABLE_QOS,)) -> None:
        """Create the channel of `topic` now (with its offered QoS profiles)."""
        self._w.submit((_add_channel, topic, type_name, tuple(qos)))

    def record_message(self, topic: str, type_name: str, data: bytes, log_time_ns: int,
                       publish_time_ns: int | None = None,
                       qos: QosProfile = RELIABLE_QOS) -> None:
        """A message (CDR) on `topic`; its channel is created on first use.

        A topic already recorded with another type, or a type whose definition
        is not installed, is counted as a bad item in :attr:`status`.
        """
        self._w.submit((_write_any, topic, type_name, data, int(log_time_ns),
                        int(log_time_ns if publish_time_ns is None else publish_time_ns), qos))

    def add_metadata(self, name: str, record: Mapping[str, str]) -> None:
        """Write a metadata record (string map)."""
        self._w.submit((_write_metadata, name, {str(k): str(v) for k, v in record.items()}))

    @property
    def status(self) -> WriterStatus:
        """Writer status: ``level`` 0 OK / 1 WARN / 2 ERROR, ``message``, counts."""
        s = self._w.snapshot()
        s.extra["rejected_applied"] = self.rejected
        return s

    def diagnostic_values(self) -> list[tuple[str, str]]:
        """Key/value pairs for a ``DiagnosticStatus`` about recording."""
        s = self.status
        return [("bag_path", s.path), ("bag_state", s.message),
                ("bag_written", str(s.written)), ("bag_queued", str(s.queued)),
                ("bag_dropped", str(s.dropped)), ("bag_bytes", str(s.bytes_written)),
                ("bag_flushed_messages", str(s.flushed_messages))]

    def close(self) -> WriterStatus:
        """Drain, finish the file (summary + rosbag2 record) and stop. Idempotent."""
        return self._w.finish()

    finish = close

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class Recorder(TopicRecorder):
    """Record one twin run into an MCAP file (rosbag2 layout), off the caller's thread.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file to create.
    command_topic, state_topic, diagnostics_topic, applied_topic, clock_topic : str
        Fully resolved topic names (use the node's namespace); `clock_topic` None
        records no clock channel. A bank has no single command topic
        (`command_topic` None): its commands are recorded with
        :meth:`record_message` on their own topics.
    command_qos, state_qos : QosProfile
        The QoS offered on those topics (stored as ``offered_qos_profiles``).
    flush_interval_s : float
        Longest time between chunk closes: what a SIGKILL may lose.
    metadata_yaml : bool
        Also write ``metadata.yaml`` beside the file (rosbag2 folder layout).
    max_pending : int
        Queued records beyond which new ones are dropped (and counted).
    chunk_size : int
        Uncompressed bytes per MCAP chunk (a chunk also closes every `flush_interval_s`).
    fsync : bool
        fsync the file at each chunk close (survives power loss, not only SIGKILL).
    """

    def __init__(self, path: str | os.PathLike, *, command_topic: str | None = C.COMMAND_TOPIC,
                 state_topic: str = C.STATE_TOPIC,
                 diagnostics_topic: str = C.DIAGNOSTICS_TOPIC,
                 applied_topic: str = C.APPLIED_TOPIC, clock_topic: str | None = None,
                 command_qos: QosProfile = SENSOR_DATA_QOS,
                 state_qos: QosProfile = SENSOR_DATA_QOS,
                 flush_interval_s: float = 0.5, metadata_yaml: bool = False,
                 max_pending: int = 2_000_000, chunk_size: int = 256 * 1024,
                 fsync: bool = True) -> None:
        topics = {"state": state_topic, "diagnostics": diagnostics_topic,
                  "applied_input": applied_topic}
        if command_topic:
            topics["command"] = command_topic
        if clock_topic:
            topics["clock"] = clock_topic
        self._epoch_ns: int | None = None
        self._dt_ns: int | None = None

        def setup(bag) -> None:
            if command_topic:
                bag.add_channel(command_topic, C.COMMAND_TYPE, (command_qos,))
            bag.add_channel(state_topic, C.STATE_TYPE, (state_qos,))
            bag.add_channel(diagnostics_topic, C.DIAGNOSTICS_TYPE, (RELIABLE_QOS,))
            bag.add_channel(applied_topic, C.APPLIED_TYPE, (RELIABLE_QOS,))
            if clock_topic:
                bag.add_channel(clock_topic, C.CLOCK_TYPE, (RELIABLE_QOS,))

        super().__init__(path, flush_interval_s=flush_interval_s, metadata_yaml=metadata_yaml,
                         max_pending=max_pending, chunk_size=chunk_size, fsync=fsync,
                         _setup=setup)
        self.topics = topics

    # -- metadata ---------------------------------------------------------------------------
    def record_metadata(self, resolved, *, epoch_ns: int, dt_s: float | None = None,
                        dt_ns: int | None = None, start_wall_ns: int | None = None,
                        y0: Sequence[float] | None = None, first_step: int = 0,
                        start_full_state: Sequence[float] | None = None,
                        extra: Mapping[str, Any] | None = None,
                        actuators: Sequence[tuple[str, Any]] | None = None) -> None:
        """Write the ``dea_twin`` metadata record (once, before the first applied input).

        `resolved` is the node's ``ResolvedParams`` or its ``as_dict()``; `dt_s`
        the exact step given to ``FixedStepDP5`` (or `dt_ns`, with dt_s = dt_ns·1e-9
        as the node computes it); `epoch_ns` the stamp of step 0; `y0` the
        state restored by a reset (default: the rest state); `first_step` and
        `start_full_state` for a recording that starts mid-run. See
        :func:`dea_twin.bag.contract.run_metadata_record`. Raises ``ValueError``
        on invalid arguments (checked before anything is queued). `actuators`: a
        bank's (name, resolved parameters) pairs.
        """
        rec = C.run_metadata_record(
            resolved, dt_s=dt_s, dt_ns=dt_ns, epoch_ns=epoch_ns,
            start_wall_ns=time.time_ns() if start_wall_ns is None else start_wall_ns,
            y0=y0, first_step=first_step, start_full_state=start_full_state,
            topics=self.topics, extra=extra, actuators=actuators)
        self._epoch_ns = int(rec["epoch_ns"])
        self._dt_ns = int(rec["dt_ns"])
        self._w.submit((_write_metadata, C.METADATA_NAME, rec))
        self._w.wake()

    # -- hot path: append only ---------------------------------------------------------------
    def record_command(self, data: bytes, recv_time_ns: int,
                       publish_time_ns: int | None = None) -> None:
        """A ``voltage_cmd`` message as received (raw CDR) at `recv_time_ns`."""
        if "command" not in self.topics:
            raise ValueError("this recorder has no `command_topic` (a bank); record its commands "
                             "with record_message(topic, type, data, time)")
        self._w.submit((_write_raw, self.topics["command"], data, recv_time_ns,
                        recv_time_ns if publish_time_ns is None else publish_time_ns))

    def record_state(self, data: bytes, time_ns: int) -> None:
        """A published ``state`` message (CDR) with its log time."""
        self._w.submit((_write_raw, self.topics["state"], data, time_ns, time_ns))

    def record_diagnostics(self, data: bytes, time_ns: int) -> None:
        """A published ``/diagnostics`` message (CDR)."""
        self._w.submit((_write_raw, self.topics["diagnostics"], data, time_ns, time_ns))

    def record_clock(self, data: bytes, time_ns: int) -> None:
        """A published ``/clock`` message (CDR); needs `clock_topic`."""
        if "clock" in self.topics:
            self._w.submit((_write_raw, self.topics["clock"], data, time_ns, time_ns))

    def record_applied(self, step: int, voltage_V: float, cause: str | int = "command") -> None:
        """The held voltage is `voltage_V` from step `step` on.

        `cause` is "start" (first record, at the first step), "reset" (the state
        was reset to y0 at `step`), "command" or "timeout" (or the event code).
        Invalid records (non-finite voltage, step out of range, unknown cause)
        are counted in :attr:`rejected`, never raised.
        """
        self._w.submit((_write_applied, self, step, voltage_V, cause))

    def record_applied_rows(self, rows: Sequence[tuple[int, int, float, str | int]]) -> None:
        """A bank's applied-input records, (step, actuator, voltage_V, cause) each, as one message.

        Invalid rows are counted in :attr:`rejected` and left out.
        """
        if rows:
            self._w.submit((_write_bank_applied, self, tuple(rows)))

    def record_applied_block(self, block) -> None:
        """:meth:`record_applied_rows` of rows given as an array (m, 4) of floats
        [step, actuator, voltage_V, cause code], as one message (the same bytes)."""
        if len(block):
            self._w.submit((_write_bank_applied_block, self, block))


def _write_applied(bag, rec: Recorder, step, voltage_V, cause) -> None:
    try:
        event = C.CAUSES[cause] if isinstance(cause, str) else int(cause)
        step, voltage_V = int(step), float(voltage_V)
        C.check_applied(step, voltage_V, event)
    except (KeyError, TypeError, ValueError):
        rec.rejected += 1
        return
    epoch = rec._epoch_ns or 0
    dt_ns = rec._dt_ns or 0
    t = epoch + step * dt_ns
    bag.write(rec.topics["applied_input"], C.encode_applied(step, voltage_V, event), t, t)


def _write_bank_applied(bag, rec: Recorder, rows) -> None:
    good = []
    for step, actuator, voltage_V, cause in rows:
        try:
            event = C.CAUSES[cause] if isinstance(cause, str) else int(cause)
            step, actuator, voltage_V = int(step), int(actuator), float(voltage_V)
            C.check_applied(step, voltage_V, event)
            if actuator < 0:
                raise ValueError(actuator)
        except (KeyError, TypeError, ValueError):
            rec.rejected += 1
            continue
        good.append((step, actuator, voltage_V, event))
    if not good:
        return
    t = (rec._epoch_ns or 0) + good[0][0] * (rec._dt_ns or 0)
    bag.write(rec.topics["applied_input"], C.encode_bank_applied_rows(good), t, t)


def _write_bank_applied_block(bag, rec: Recorder, block) -> None:
    import numpy as np
    step, actuator, voltage, event = block.T
    good = ((step >= 0) & (step < C._MAX_EXACT_STEP) & (step == np.floor(step))
            & (actuator >= 0) & (actuator == np.floor(actuator)) & np.isfinite(voltage)
            & np.isin(event, list(C.CAUSES.values())))
    if not good.all():
        rec.rejected += int((~good).sum())
        block = block[good]
    if not len(block):
        return
    t = (rec._epoch_ns or 0) + int(block[0, 0]) * (rec._dt_ns or 0)
    bag.write(rec.topics["applied_input"], C.encode_bank_applied_block(block), t, t)
