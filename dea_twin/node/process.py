"""``dea-twin node`` (and ``python -m dea_twin.node``): the twin node as a process.

Runs a :class:`~dea_twin.node.twin_node.DeaTwinNode` until Ctrl-C / SIGTERM, configuring
and activating it first unless ``autostart`` is off, and stops it in order: the spin
thread, the engine, the sinks (everything queued is written), the executor, rclpy.
"""
from __future__ import annotations

import gc
import os
import signal
import sys
import threading
from typing import Sequence

import rclpy
import rclpy.signals
from rclpy.executors import ExternalShutdownException

from ..runtime import parameters as node_params
from ..runtime.osthread import name_this_thread
from ..runtime.sinks import Sink
from ..runtime.stop import SignalStop
from .session import make_executor
from .twin_node import DeaTwinNode

__all__ = ["main", "run_node"]


def run_node(argv: Sequence[str] | None = None, *, sinks: Sequence[Sink] = ()) -> int:
    """Run the twin node until Ctrl-C / SIGTERM; returns the exit status (0 on a clean stop)."""
    args = list(sys.argv if argv is None else argv)
    try:
        rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    except Exception as exc:  # malformed --ros-args: rcl says why
        print(f"dea-twin node: error: cannot start ROS with these arguments: "
              f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 2
    signals = SignalStop()
    stop = signals.event
    stopping = ""
    node = None
    executor = None
    spin_thread = None
    try:
        try:
            node = DeaTwinNode(sinks=sinks)
        except node_params.ParameterValueError as exc:
            print(f"dea-twin node: error: {exc}", file=sys.stderr)
            return 2
        executor = make_executor()
        executor.add_node(node)
        if node.get_parameter("autostart").value:
            node.exit_on_config_failure = True
            # says so when it compiles the kernels, the observer's too (jitcache.warm_up)
            node.trigger_configure()
            node.exit_on_config_failure = False
            if node.config_error is not None:
                return 2   # the ERROR line said why; a lifecycle manager would set autostart off
            if node.lifecycle_label == "inactive":
                # what start-up allocated (rclpy's, numba's, the bank's) never becomes garbage:
                # frozen, no collection walks it while the engine runs (a full one of these
                # objects holds the GIL, which the integration thread needs, for tens of ms)
                gc.collect()
                gc.freeze()
                node.trigger_activate()
        spin_thread = threading.Thread(target=_spin, args=(executor, stop), name="dea_twin-spin")
        spin_thread.start()
        signals.wait()   # bounded waits: see runtime/stop.py
        stopping = (f"stopping on {signal.Signals(signals.signum).name}" if signals.signum
                    else "stopping")
        return 0
    finally:
        stop.set()
        # the spin loop sees `stop` within one spin_once timeout; the node's shutdown then
        # destroys its endpoints with no executor waiting on them (ros2/rclpy#1284)
        if spin_thread is not None:
            spin_thread.join(2.0)
        if node is not None:
            node.shutdown()
            if stopping:
                node.get_logger().info(f"{stopping}: {node.run_summary()}")
        if executor is not None:
            executor.shutdown(timeout_sec=0.5)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        signals.restore()


def _spin(executor, stop: threading.Event) -> None:
    name_this_thread()
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    except (ExternalShutdownException, KeyboardInterrupt):
        pass
    except Exception as exc:  # an executor failure must still end the process cleanly
        print(f"dea-twin node: executor stopped: {exc!r}", file=sys.stderr)
        stop.set()


def main(argv: Sequence[str] | None = None, *, fast_exit: bool = True) -> int:
    """Entry point of ``dea-twin node`` and ``python -m dea_twin.node``.

    With `fast_exit`, the process ends with ``os._exit`` once everything has been
    closed explicitly: the interpreter's own teardown (numba, DDS) takes about
    0.5 s here, and a node should stop within a second of SIGINT/SIGTERM.
    """
    # a shorter GIL switch interval keeps the integration thread's wake-ups punctual
    sys.setswitchinterval(5e-4)
    rc = run_node(argv)
    if fast_exit:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc
