"""The node's bag recorder: a :class:`~dea_twin.runtime.sinks.Sink` feeding a :class:`Recorder`.

Attach it to the node (``DeaTwinNode(sinks=[BagSink(path)])``, or set the node's
``record_path`` parameter: :data:`dea_twin.runtime.sinks.OPTIONAL_SINKS`). The file
is created when the node activates (:class:`RunInfo` gives the resolved topic
names); every hook only queues work for the recorder's writer thread. ROS-free:
the sink interface module (``dea_twin.runtime.sinks``) does not import rclpy.

Lifecycle. One file holds one run of one integrator: a deactivation followed
by an activation continues the same run (same epoch and step, k goes on), so
it stays in the same file, and so do pauses, resumes and resets. An
activation that does not continue the file's run (after cleanup/configure: k
back at 0, a new epoch, other parameters or topics) finishes the file and
starts the next one, ``run.mcap``, ``run.1.mcap``, ``run.2.mcap``, ... Each
file has its own ``dea_twin`` metadata record and replays on its own. The
activations and the node's run events (reset, pause, resume, fault, stop) of a
file are listed in its ``dea_twin_events`` record.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..runtime.sinks import (AppliedInput, AppliedInputs, CommandRecord, PublishedMessage, RunEvent,
                             RunInfo, Sink)
from . import contract as C
from .recorder import Recorder
from .writer import SENSOR_DATA_QOS, QosProfile, WriterStatus

__all__ = ["BagSink", "numbered_path"]


def _event(cause) -> float:
    """The cause code of an applied row (-1, rejected by the recorder, when unknown)."""
    if isinstance(cause, str):
        return float(C.CAUSES.get(cause, -1))
    try:
        return float(int(cause))
    except (TypeError, ValueError):
        return -1.0


def numbered_path(path: str | os.PathLike, index: int) -> Path:
    """``run.mcap`` for index 0, then ``run.1.mcap``, ``run.2.mcap``, ..."""
    p = Path(path)
    if index == 0:
        return p
    return p.with_name(f"{p.stem}.{index}{p.suffix}") if p.suffix else p.with_name(f"{p.name}.{index}")


class BagSink(Sink):
    """Record what the node receives, applies and publishes into MCAP files, one per run.

    Parameters
    ----------
    path : str or Path
        The first ``.mcap`` file (created on the first activation); later runs of the
        node (after cleanup/configure) go to :func:`numbered_path` ``(path, 1)``, ...
        Existing files of those names are replaced.
    command_qos, state_qos : QosProfile
        Stored as ``offered_qos_profiles`` of those channels.
    **recorder_options
        Passed to :class:`Recorder` (``flush_interval_s``, ``metadata_yaml``, ...).
    """

    wants_cdr = True
    sample_period_s = None
    #: a bank's applied rows are written in messages of at most this many rows
    BANK_BATCH_ROWS = 1024

    def __init__(self, path: str | os.PathLike, *, command_qos: QosProfile = SENSOR_DATA_QOS,
                 state_qos: QosProfile = SENSOR_DATA_QOS, **recorder_options: Any) -> None:
        self.path = path
        self._opts = dict(recorder_options, command_qos=command_qos, state_qos=state_qos)
        self.recorder: Recorder | None = None
        self.paths: list[Path] = []          # every file started so far, in order
        self.events: list[dict] = []         # events of the current file
        self._run_key: tuple | None = None
        self._last_step = 0
        self._bank = False
        self._bank_rows: list[np.ndarray] = []   # a bank's applied rows not yet written: (m, 4)
        self._bank_count = 0                      # ... rows in them

    # -- hooks (dispatcher thread) --------------------------------------------------------------
    @staticmethod
    def _key(info: RunInfo) -> tuple:
        return (int(info.epoch_ns), int(info.dt_ns),
                json.dumps(info.params, sort_keys=True, default=str),
                json.dumps(dict(info.topics or {}), sort_keys=True), bool(info.publish_clock),
                json.dumps(list(info.actuators), sort_keys=True, default=str))

    def on_start(self, info: RunInfo) -> None:
        key = self._key(info)
        first_step = int(info.first_step)
        if self.recorder is not None and key == self._run_key and first_step >= self._last_step:
            # the same run goes on (deactivate/activate): same file, no second metadata record
            self._event("activate", first_step, int(info.start_wall_ns), info.mode)
            self._last_step = first_step
            return
        if self.recorder is not None:
            self._finish_file()
        t = dict(info.topics or {})
        path = numbered_path(self.path, len(self.paths))
        self.paths.append(path)
        bank = tuple(info.actuators or ())
        self.recorder = Recorder(
            path, command_topic=None if bank else t.get("voltage_cmd", C.COMMAND_TOPIC),
            state_topic=t.get("state", C.STATE_TOPIC),
            diagnostics_topic=t.get("diagnostics", C.DIAGNOSTICS_TOPIC),
            applied_topic=t.get("applied_input", C.APPLIED_TOPIC),
            clock_topic=t.get("clock"), **self._opts)
        if "commands" in t:
            self.recorder.topics["commands"] = t["commands"]
        self._bank = bool(bank)
        self._bank_rows, self._bank_count = [], 0
        self._run_key = key
        self._last_step = first_step
        self.events = []
        self._event("activate", first_step, int(info.start_wall_ns), info.mode)
        self.recorder.record_metadata(
            info.params, dt_ns=int(info.dt_ns), epoch_ns=int(info.epoch_ns),
            start_wall_ns=int(info.start_wall_ns), first_step=first_step,
            extra={"node_name": info.node_name, "namespace": info.namespace,
                   "mode": info.mode, "publish_clock": bool(info.publish_clock),
                   "recorded_package_version": info.version,
                   "file_index": len(self.paths) - 1,
                   # the live observer's settings: `dea-twin estimate` then runs with them
                   **({"observer": info.observer} if getattr(info, "observer", None) else {})},
            actuators=bank or None)

    def on_command(self, rec: CommandRecord) -> None:
        if self.recorder is None:
            return
        if self._bank:
            self.recorder.record_message(rec.topic, rec.type_name, rec.cdr, rec.recv_ns,
                                         qos=self._opts["command_qos"])
        else:
            self.recorder.record_command(rec.cdr, rec.recv_ns)

    def on_applied(self, rec: AppliedInput) -> None:
        if self.recorder is None:
            return
        self._last_step = max(self._last_step, int(rec.step))
        if not self._bank:
            self.recorder.record_applied(rec.step, rec.voltage_V, rec.cause)
            return
        try:
            row = np.array([[rec.step, rec.actuator, rec.voltage_V, _event(rec.cause)]],
                           dtype=np.float64)
        except (TypeError, ValueError):   # not a row at all: the recorder counts it as rejected
            self._flush_rows()
            self.recorder.record_applied_rows([(rec.step, rec.actuator, rec.voltage_V, rec.cause)])
            return
        self._add_rows(row)

    def on_applied_rows(self, rec: AppliedInputs) -> None:
        if self.recorder is None:
            return
        if not self._bank:
            for row in rec.rows():
                self.on_applied(row)
            return
        self._last_step = max(self._last_step, int(rec.step))
        m = len(rec.actuators)
        block = np.empty((m, 4))
        block[:, 0] = rec.step
        block[:, 1] = rec.actuators
        block[:, 2] = rec.voltages_V
        block[:, 3] = _event(rec.cause)
        self._add_rows(block)

    def _add_rows(self, block: np.ndarray) -> None:
        # a bank changes many held values per step: messages of BANK_BATCH_ROWS rows, the rest
        # written at the next state message at the latest (what a crash may lose is bounded)
        self._bank_rows.append(block)
        self._bank_count += len(block)
        if self._bank_count >= self.BANK_BATCH_ROWS:
            rows = np.concatenate(self._bank_rows)
            full = len(rows) - len(rows) % self.BANK_BATCH_ROWS
            for j in range(0, full, self.BANK_BATCH_ROWS):
                self.recorder.record_applied_block(rows[j:j + self.BANK_BATCH_ROWS])
            self._bank_rows = [rows[full:]] if full < len(rows) else []
            self._bank_count = len(rows) - full

    def _flush_rows(self) -> None:
        if self._bank_rows and self.recorder is not None:
            self.recorder.record_applied_block(np.concatenate(self._bank_rows))
        self._bank_rows, self._bank_count = [], 0

    def on_published(self, rec: PublishedMessage) -> None:
        r = self.recorder
        if r is None or rec.cdr is None:
            return
        if rec.topic == r.topics["state"]:
            self._flush_rows()
            r.record_state(rec.cdr, rec.publish_ns)
        elif rec.topic == r.topics["diagnostics"]:
            r.record_diagnostics(rec.cdr, rec.publish_ns)
        elif rec.topic == r.topics.get("clock"):
            r.record_clock(rec.cdr, rec.publish_ns)
        elif rec.topic != r.topics["applied_input"]:  # recorded from on_applied already
            r.record_message(rec.topic, rec.type_name, rec.cdr, rec.publish_ns)

    def on_event(self, rec: RunEvent) -> None:
        if self.recorder is not None:
            self._flush_rows()
            self._last_step = max(self._last_step, int(rec.step))
            self._event(rec.kind, rec.step, rec.wall_ns, rec.detail)

    def _event(self, kind: str, step: int, wall_ns: int, detail: str = "") -> None:
        self.events.append({"kind": kind, "step": int(step), "wall_ns": int(wall_ns),
                            "detail": detail})

    def _finish_file(self) -> None:
        self._flush_rows()
        self.recorder.add_metadata("dea_twin_events", {"events": json.dumps(self.events)})
        self.recorder.close()

    def close(self) -> None:
        if self.recorder is not None:
            self._finish_file()

    # -- for the node's diagnostics (any thread) ---------------------------------------------------
    @property
    def status(self) -> WriterStatus | None:
        return None if self.recorder is None else self.recorder.status

    def diagnostic_values(self) -> list[tuple[str, str]]:
        if self.recorder is None:
            return [("bag_path", str(self.path)), ("bag_state", "waiting for activation")]
        return self.recorder.diagnostic_values() + [("bag_files", str(len(self.paths)))]
