"""Bounded waits for the ROS-free engine tests."""
from __future__ import annotations

import time


def wait_delivered(pred, what: str, disp, timeout_s: float = 30.0) -> None:
    """Wait until `pred()` holds, the dispatcher `disp` having delivered its queue first;
    fail naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        disp.flush()
        if pred():
            return
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.001)
