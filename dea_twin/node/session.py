"""rclpy set up for a command-line tool that stops on Ctrl-C / SIGTERM without tracebacks."""
from __future__ import annotations

import os
import threading
from typing import Callable, Sequence

from ..runtime.stop import SignalStop


def start_ros(argv: Sequence[str]) -> tuple[threading.Event, Callable[[], None]]:
    """Initialise rclpy without its own signal handlers; SIGINT/SIGTERM set the returned event.

    Returns ``(stop, finish)``: call ``finish()`` once the tool's nodes are destroyed; it
    shuts rclpy down and restores the previous signal handlers.
    """
    import rclpy
    import rclpy.signals

    signals = SignalStop()
    try:
        rclpy.init(args=list(argv), signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    except BaseException:
        signals.restore()
        raise

    def finish() -> None:
        rclpy.try_shutdown()
        signals.restore()

    return signals.event, finish


def make_executor(env_var: str = "DEA_TWIN_EXECUTOR"):
    """The executor of a tool's nodes: rclpy's events executor, which costs far less CPU
    per callback than the wait-set based ``SingleThreadedExecutor`` (measured: see
    msgs_doc/node.md); ``<env_var>=single`` selects the classic one."""
    if os.environ.get(env_var, "events") == "events":
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor()
        except ImportError:
            pass
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor()
