"""An executor spun in a thread of the test process, stopped without a race.

``threading.Thread(target=executor.spin)`` ended by ``executor.shutdown()`` from another
thread is racy in rclpy 7.1.6: ``shutdown`` sets its flag and then (its wait test is
always false) destroys the executor's guard condition at once, while ``spin`` may still be
in ``spin_once`` using it. The spin thread then dies with ``InvalidHandle: cannot use
Destroyable because destruction was requested`` (pytest reports it as an unhandled thread
exception). Here the thread spins ``spin_once`` until an event, is joined, and only then is
the executor shut down.

Do not destroy a spun node's subscriptions or publishers from another thread either
(ros2/rclpy#1284: the executor may be adding their event handlers to its wait set, and
dies the same way); make endpoints that come and go on a node that no executor spins, or
run what destroys them (a twin's lifecycle cleanup and shutdown) in the spin thread with
:func:`in_spin_thread`, where a node's own lifecycle services run them.
"""
from __future__ import annotations

import contextlib
import threading

__all__ = ["spinning", "in_spin_thread"]


@contextlib.contextmanager
def spinning(context, *nodes, timeout_s: float = 10.0):
    """Spin `nodes` (in `context`) in a daemon thread for the ``with`` block; yield the executor."""
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=context)
    for n in nodes:
        ex.add_node(n)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and context.ok():
            ex.spin_once(timeout_sec=0.05)
    th = threading.Thread(target=spin, name="test-spin", daemon=True)
    th.start()
    try:
        yield ex
    finally:
        stop.set()
        th.join(timeout_s)
        assert not th.is_alive(), f"the spin thread did not stop within {timeout_s} s"
        ex.shutdown(timeout_sec=0)


def in_spin_thread(executor, fn, timeout_s: float = 30.0):
    """``fn()`` run by the thread that spins `executor` (a task of it: the executor wakes for
    it and runs it between callbacks), waited for; its value, or its exception raised here."""
    done = threading.Event()
    task = executor.create_task(fn)
    task.add_done_callback(lambda _t: done.set())
    assert done.wait(timeout_s), f"the spin thread did not run {fn!r} within {timeout_s} s"
    return task.result()
