"""A published state's messages as CDR bytes, without ROS.

Each state of the engine goes out as ``state``, ``joint_states`` and one ``JointState`` per
other output topic of the contract (``msgs_doc/node.md``). :func:`state_frames` serialises
them once, as the node publishes and records them; the node calls it on its integration
thread, and an engine in a process of its own (:mod:`dea_twin.node.engine_process`) calls
it there and hands the bytes over.
"""
from __future__ import annotations

import array
from typing import Sequence

import numpy as np

from ..bag.cdr import JointStateEncoder
from .layout import JOINT_NAMES, output_names, output_topics

__all__ = ["StateEncoders", "state_frames", "state_roles"]

_NO_VALUES = np.empty(0)


def state_roles() -> dict[str, tuple[str, str]]:
    """Each message of a state: its role -> (topic name relative to the node, QoS role of
    :mod:`dea_twin.runtime.qos`), in the order :func:`state_frames` gives them."""
    return {"state": ("state", "state"), "joint_states": ("joint_states", "joint_states"),
            **{t: (t, "state") for t in output_topics()}}


class StateEncoders:
    """CDR encoders of ``state``, ``joint_states`` and the other output topics for fixed
    names and frame_id."""

    def __init__(self, joint_names: Sequence[str], actuators: Sequence[str], frame_id: str,
                 bank: Sequence[str] = ()) -> None:
        self.frame_id = frame_id
        self.bank = tuple(bank)
        self.state = JointStateEncoder(joint_names, frame_id)
        self.joints = JointStateEncoder(actuators, frame_id)   # joint_states
        self.outputs = {t: JointStateEncoder(output_names(t, bank), frame_id)   # other topics
                        for t in output_topics()}


def state_frames(enc: StateEncoders, s) -> list[tuple[str, bytes]]:
    """``(topic role, CDR bytes)`` of each message of state `s` (a
    :class:`~dea_twin.runtime.engine.StateOut`), in the order they are published: ``state``,
    ``joint_states``, then each other output topic."""
    if enc.bank:
        data = enc.state.encode(s.stamp_ns, s.position, s.velocity, s.effort)
    else:
        data = enc.state.encode(s.stamp_ns, *(array.array("d", v) for v in
                                              (s.position, s.velocity, s.effort)))
    # joint_states per actuator: position λ, velocity dλ/dt, effort the voltage held from this
    # step on
    frames = [("state", data), ("joint_states", enc.joints.encode(
        s.stamp_ns, np.ascontiguousarray(s.position[0::len(JOINT_NAMES)], dtype=np.float64),
        np.ascontiguousarray(s.velocity[0::len(JOINT_NAMES)], dtype=np.float64),
        np.ascontiguousarray(s.u, dtype=np.float64)))]
    for topic, values in s.outputs.items():
        frames.append((topic, enc.outputs[topic].encode(
            s.stamp_ns, np.ascontiguousarray(values, dtype=np.float64), _NO_VALUES, _NO_VALUES)))
    return frames
