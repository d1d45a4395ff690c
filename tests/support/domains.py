"""ROS domain ids for the graph tests, each held by one test session alone on this machine.

A domain derived from the process id (``101 + pid % 100``) collides now and then
with another test session running at the same time (a second clone, a developer's
run beside CI): two ``/t1`` twins in one domain then answer each other's clients.
:func:`free_domain` takes an exclusive lock file per domain instead, kept until the
process exits, so concurrent sessions never share a domain.
"""
from __future__ import annotations

import fcntl
import os
import tempfile

__all__ = ["free_domain", "isolated_context"]

#: Fast DDS derives ports from the domain id; 232 is the largest valid one.
_LAST = 232
_held: list[int] = []        # lock file descriptors, open until exit


def free_domain() -> int:
    """A ROS domain id in 1..232 that no other caller holds (0, the default, is left alone)."""
    start = os.getpid() % _LAST
    for i in range(_LAST):
        d = 1 + (start + i) % _LAST
        fd = os.open(os.path.join(tempfile.gettempdir(), f"dea_twin_ros_domain_{d}.lock"),
                     os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held.append(fd)
        return d
    raise RuntimeError("every ROS domain id 1..232 is held by other test sessions on this machine")


def isolated_context(domain: int):
    """An initialised ``rclpy.Context`` on `domain` with localhost-only discovery.

    rclpy reads the discovery range from the environment at init; it is set for the
    call and restored after it, so the rest of the session keeps its environment.
    """
    import rclpy
    ctx = rclpy.Context()
    keys = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    try:
        rclpy.init(context=ctx, domain_id=int(domain))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return ctx
