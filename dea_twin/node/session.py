"""rclpy set up for a command-line tool that stops on Ctrl-C / SIGTERM without tracebacks."""
from __future__ import annotations

import signal
import threading
from typing import Callable, Sequence


def start_ros(argv: Sequence[str]) -> tuple[threading.Event, Callable[[], None]]:
    """Initialise rclpy without its own signal handlers; SIGINT/SIGTERM set the returned event.

    Returns ``(stop, finish)``: call ``finish()`` once the tool's nodes are destroyed; it
    shuts rclpy down and restores the previous signal handlers.
    """
    import rclpy
    import rclpy.signals

    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rclpy.init(args=list(argv), signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    except BaseException:
        for s, h in old.items():
            signal.signal(s, h)
        raise

    def finish() -> None:
        rclpy.try_shutdown()
        for s, h in old.items():
            signal.signal(s, h)

    return stop, finish
