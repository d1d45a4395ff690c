"""``dea-twin drive``: publish a voltage waveform on ``voltage_cmd`` as a separate node.

Sample i is U(i/rate), sent at wall time start + i/rate, where start is the
moment of the first sample; the first sample is sent only once a subscription
is matched, so the twin sees the waveform from its t = 0. A late sample is sent
as soon as possible with its own value (never skipped, never re-timed).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, Float64MultiArray

__all__ = ["WaveformDriver", "DriveResult", "bank_waveforms"]


@dataclass
class DriveResult:
    """What the driver sent."""

    samples: int
    start_mono_ns: int | None
    start_wall_ns: int | None
    duration_s: float
    late_max_s: float
    matched: bool


def bank_waveforms(waveforms, n: int, phase_step_deg: float = 0.0) -> list:
    """One waveform per actuator of a bank: as given (one each), or one for all.

    With one waveform and `phase_step_deg`, actuator i runs it delayed by i·phase_step
    of its period (a travelling wave across the bank); that needs a periodic waveform.
    Returns callables t_s -> volts.
    """
    waveforms = list(waveforms)
    if len(waveforms) == n:
        if phase_step_deg:
            raise ValueError("`--phase-step` applies to one waveform for all actuators")
        return waveforms
    if len(waveforms) != 1:
        raise ValueError(f"give one `--waveform` for all {n} actuators or one per actuator, "
                         f"got {len(waveforms)}")
    w = waveforms[0]
    if not phase_step_deg:
        return [w] * n
    period = w.period_s
    if not period:
        raise ValueError(f"`--phase-step` needs a periodic waveform; {w.spec} has no period")
    return [(lambda t, d=i * phase_step_deg / 360.0 * period: w(t - d)) for i in range(n)]


class WaveformDriver(Node):
    """A node that publishes ``waveform(t)`` on ``voltage_cmd`` at `rate_hz`.

    With `bank` (a list of waveforms, one per actuator in the bank's order) it
    publishes them together on ``commands`` (``std_msgs/msg/Float64MultiArray``).
    """

    def __init__(self, waveform, *, rate_hz: float = 500.0, node_name: str = "dea_drive",
                 reliability: str = "reliable", bank=None, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        if not (rate_hz > 0):
            raise ValueError(f"`rate_hz` must be positive, got {rate_hz!r}")
        self.waveform = waveform
        self.bank = list(bank) if bank else None
        self.rate_hz = float(rate_hz)
        rel = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
        qos = QoSProfile(depth=10, reliability=rel)
        self.pub = (self.create_publisher(Float64MultiArray, "commands", qos) if self.bank
                    else self.create_publisher(Float64, "voltage_cmd", qos))
        #: Called once a subscriber is matched, right before the first sample.
        self.on_matched = None

    def wait_matched(self, stop: threading.Event, timeout_s: float | None = None) -> bool:
        """Wait until a subscription on ``voltage_cmd`` is matched (no executor needed)."""
        t_end = None if timeout_s is None else time.monotonic() + timeout_s
        while not stop.is_set():
            if self.pub.get_subscription_count() > 0:
                return True
            if t_end is not None and time.monotonic() > t_end:
                return False
            stop.wait(0.02)
        return False

    def run(self, duration_s: float | None, stop: threading.Event,
            match_timeout_s: float | None = None) -> DriveResult:
        """Publish until `duration_s` (None: until `stop`) after the first sample."""
        if not self.wait_matched(stop, match_timeout_s):
            return DriveResult(0, None, None, 0.0, 0.0, False)
        if self.on_matched is not None:
            self.on_matched()
        period_ns = 1e9 / self.rate_hz
        n_total = None if duration_s is None else int(round(duration_s * self.rate_hz)) + 1
        start = time.monotonic_ns()
        start_wall = time.time_ns()
        i = 0
        late_max = 0
        msg = Float64MultiArray() if self.bank else Float64()
        while not stop.is_set() and (n_total is None or i < n_total):
            due = start + i * period_ns
            now = time.monotonic_ns()
            if now < due:
                stop.wait((due - now) * 1e-9)
                if stop.is_set():
                    break
            else:
                late_max = max(late_max, now - due)
            t = i / self.rate_hz
            if self.bank:
                msg.data = [float(w(t)) for w in self.bank]
            else:
                msg.data = float(self.waveform(t))
            self.pub.publish(msg)
            i += 1
        return DriveResult(i, start, start_wall, (i - 1) / self.rate_hz if i else 0.0,
                           late_max * 1e-9, True)
