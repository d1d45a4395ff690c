"""The node's bag recorder: a :class:`~dea_twin.node.sinks.Sink` feeding a :class:`Recorder`.

Attach it to the node (``DeaTwinNode(sinks=[BagSink(path)])``, or append
:func:`demo_sink_factory` to ``dea_twin.node.demo.SINK_FACTORIES``). The file
is created when the node activates (:class:`RunInfo` gives the resolved topic
names); every hook only queues work for the recorder's writer thread. ROS-free:
the sink interface module does not import rclpy.
"""
from __future__ import annotations

import json
import os
from typing import Any

from ..node.sinks import AppliedInput, CommandRecord, PublishedMessage, RunEvent, RunInfo, Sink
from . import contract as C
from .recorder import Recorder
from .writer import SENSOR_DATA_QOS, QosProfile, WriterStatus

__all__ = ["BagSink", "demo_sink_factory"]


class BagSink(Sink):
    """Record what the node receives, applies and publishes into one MCAP file.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file (created on the first activation).
    command_qos, state_qos : QosProfile
        Stored as ``offered_qos_profiles`` of those channels.
    **recorder_options
        Passed to :class:`Recorder` (``flush_interval_s``, ``metadata_yaml``, ...).
    """

    wants_cdr = True
    sample_period_s = None

    def __init__(self, path: str | os.PathLike, *, command_qos: QosProfile = SENSOR_DATA_QOS,
                 state_qos: QosProfile = SENSOR_DATA_QOS, **recorder_options: Any) -> None:
        self.path = path
        self._opts = dict(recorder_options, command_qos=command_qos, state_qos=state_qos)
        self.recorder: Recorder | None = None
        self.events: list[dict] = []
        self._state_topic = None

    # -- hooks (dispatcher thread) --------------------------------------------------------------
    def on_start(self, info: RunInfo) -> None:
        t = dict(info.topics or {})
        if self.recorder is None:
            self.recorder = Recorder(
                self.path, command_topic=t.get("voltage_cmd", C.COMMAND_TOPIC),
                state_topic=t.get("state", C.STATE_TOPIC),
                diagnostics_topic=t.get("diagnostics", C.DIAGNOSTICS_TOPIC),
                applied_topic=t.get("applied_input", C.APPLIED_TOPIC),
                clock_topic=t.get("clock"), **self._opts)
        self._state_topic = self.recorder.topics["state"]
        full = getattr(info, "full_state", None)
        self.recorder.record_metadata(
            info.params, dt_ns=int(info.dt_ns), epoch_ns=int(info.epoch_ns),
            start_wall_ns=int(info.start_wall_ns), first_step=int(info.first_step),
            start_full_state=None if full is None else list(full),
            extra={"node_name": info.node_name, "namespace": info.namespace,
                   "mode": info.mode, "publish_clock": bool(info.publish_clock),
                   "recorded_package_version": info.version})

    def on_command(self, rec: CommandRecord) -> None:
        if self.recorder is not None:
            self.recorder.record_command(rec.cdr, rec.recv_ns)

    def on_applied(self, rec: AppliedInput) -> None:
        if self.recorder is not None:
            self.recorder.record_applied(rec.step, rec.voltage_V, rec.cause)

    def on_published(self, rec: PublishedMessage) -> None:
        r = self.recorder
        if r is None or rec.cdr is None:
            return
        if rec.topic == r.topics["state"]:
            r.record_state(rec.cdr, rec.publish_ns)
        elif rec.topic == r.topics["diagnostics"]:
            r.record_diagnostics(rec.cdr, rec.publish_ns)
        elif rec.topic == r.topics.get("clock"):
            r.record_clock(rec.cdr, rec.publish_ns)
        elif rec.topic != r.topics["applied_input"]:  # recorded from on_applied already
            r.record_message(rec.topic, rec.type_name, rec.cdr, rec.publish_ns)

    def on_event(self, rec: RunEvent) -> None:
        self.events.append({"kind": rec.kind, "step": rec.step, "wall_ns": rec.wall_ns,
                            "detail": rec.detail})

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.add_metadata("dea_twin_events", {"events": json.dumps(self.events)})
            self.recorder.close()

    # -- for the node's diagnostics (any thread) ---------------------------------------------------
    @property
    def status(self) -> WriterStatus | None:
        return None if self.recorder is None else self.recorder.status

    def diagnostic_values(self) -> list[tuple[str, str]]:
        if self.recorder is None:
            return [("bag_path", str(self.path)), ("bag_state", "waiting for activation")]
        return self.recorder.diagnostic_values()


def demo_sink_factory(ctx) -> BagSink:
    """For ``dea_twin.node.demo.SINK_FACTORIES``: records ``run.mcap`` into the demo folder."""
    path = ctx.out_dir / "run.mcap"
    ctx.outputs["bag"] = str(path)
    return BagSink(path)
