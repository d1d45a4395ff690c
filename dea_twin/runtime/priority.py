"""The integration thread's scheduling priority, and the rule that keeps it from starving a machine.

Where the process may (CAP_SYS_NICE), a real-time twin's integration thread runs under
``SCHED_FIFO``: it sleeps between publish boundaries, and a busy machine then delays its
wake-ups less. That is harmless only while the thread does sleep. A twin that cannot keep up
(a large bank, a slow or overloaded machine) catches up without sleeping, and a few such
threads leave every ordinary process on the machine the kernel's 5 % real-time remainder.

So the priority governs itself: over each window of wall time the thread's own CPU time is
compared with the window. Above ``release_share`` of a core the thread goes back to the normal
scheduler (SCHED_OTHER, nice 0) and competes like any process; once it needs less than
``regain_share`` for a whole window it takes SCHED_FIFO again. A thread that keeps up sleeps
until its next wake-up whatever its load, and one that cannot keep up approaches a whole core,
so where the process has several CPUs the thresholds are 0.85 and 0.6 of a core: a bank of 300
at 500 Hz needs 0.6-0.7 of one, and without SCHED_FIFO the lag of its states was several times
longer. On a single CPU the thread would leave every other process there (the node's own
executor among them) 15 %: it yields at half the core and takes SCHED_FIFO back below a quarter
(:func:`shares_for`). Without the permission the
thread lowers its nice value instead (no release needed: the fair scheduler still shares), and
lends it to its `followers`.

The `followers` are the threads the integration thread waits for (a bank's kernel workers). A
thread under SCHED_FIFO that waits for one under the normal scheduler inherits every delay of
it: the worker competes with every process of the machine, so the integration thread's state
was late by as much (msgs_doc/node.md has the figures). So the followers share the thread's
policy: SCHED_FIFO at its priority while it holds it, the normal scheduler when it gives it up,
and the rule reads the busiest of them: the group gives SCHED_FIFO up when any of its threads
used more than the release share over a window, and takes it back when all of them used less
than the regain share. Only threads of this process are ever touched.

``DEA_TWIN_RT_PRIORITY=0`` turns SCHED_FIFO off.

Pure policy with the system calls passed in, so tests drive it with fake clocks.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Callable, Iterable

__all__ = ["ThreadPriority", "rt_priority_from_env", "shares_for"]

WINDOW_NS = 500_000_000


def shares_for(cpus: int) -> tuple[float, float]:
    """(release_share, regain_share) of one core, over a window, on a machine of `cpus` CPUs:
    above the first SCHED_FIFO is given up, below the second for a whole window it is taken
    again. Several CPUs: 0.85 and 0.6; one: 0.5 and 0.25."""
    return (0.85, 0.6) if cpus > 1 else (0.5, 0.25)


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


RELEASE_SHARE, REGAIN_SHARE = shares_for(_cpus())


def rt_priority_from_env(environ=os.environ) -> int:
    """``DEA_TWIN_RT_PRIORITY`` (default 10); 0 or a value that is no integer turns SCHED_FIFO off."""
    try:
        return max(0, int(environ.get("DEA_TWIN_RT_PRIORITY", "10")))
    except ValueError:
        return 0


def _set_fifo(prio: int) -> None:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))


def _set_normal() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _add_nice(increment: int) -> int:
    tid = threading.get_native_id()
    os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
    return os.getpriority(os.PRIO_PROCESS, tid)


def _ours(tid: int) -> int:
    """`tid` if it is a thread of this process (the calls below take any thread of the
    machine), else OSError: a follower that ended, its id perhaps taken by another task."""
    if not os.path.isdir(f"/proc/self/task/{int(tid)}"):
        raise ProcessLookupError(f"thread {tid} is not one of this process's")
    return int(tid)


def _set_nice_of(tid: int, nice: int) -> None:
    os.setpriority(os.PRIO_PROCESS, _ours(tid), nice)


def _set_fifo_of(tid: int, prio: int) -> None:
    os.sched_setscheduler(_ours(tid), os.SCHED_FIFO, os.sched_param(prio))


def _set_normal_of(tid: int) -> None:
    os.sched_setscheduler(_ours(tid), os.SCHED_OTHER, os.sched_param(0))


def _cpu_ns_of(tid: int) -> int | None:
    """CPU time (ns) of thread `tid` of this process, None if it cannot be read (it ended)."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat") as fh:
            return int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class ThreadPriority:
    """Scheduling of the calling thread: :meth:`enter` once on the thread, :meth:`update` each
    iteration (cheap between windows). :attr:`label` is what diagnostics report.
    `followers` gives the native ids of the threads that compute for this one while it waits
    (the bank's workers); each gets this thread's policy (:meth:`follow`: SCHED_FIFO, or the
    nice value) at the first window's end after it started, and `cpu_of(tid)` (ns) gives their
    CPU time for the rule."""

    def __init__(self, *, realtime: bool, rt_priority: int, nice_increment: int,
                 release_share: float = RELEASE_SHARE, regain_share: float = REGAIN_SHARE,
                 window_ns: int = WINDOW_NS,
                 wall_ns: Callable[[], int] = time.monotonic_ns,
                 cpu_ns: Callable[[], int] = time.thread_time_ns,
                 set_fifo: Callable[[int], None] = _set_fifo,
                 set_normal: Callable[[], None] = _set_normal,
                 add_nice: Callable[[int], int] = _add_nice,
                 set_nice_of: Callable[[int, int], None] = _set_nice_of,
                 set_fifo_of: Callable[[int, int], None] = _set_fifo_of,
                 set_normal_of: Callable[[int], None] = _set_normal_of,
                 cpu_of: Callable[[int], int | None] = _cpu_ns_of,
                 followers: Callable[[], Iterable[int]] = tuple) -> None:
        if not 0 < regain_share < release_share:
            raise ValueError(f"`regain_share` = {regain_share} must lie in (0, `release_share` = "
                             f"{release_share}): the two thresholds make the hysteresis")
        self.realtime = bool(realtime)
        self.rt_priority = int(rt_priority)
        self.nice_increment = int(nice_increment)
        self.release_share = float(release_share)
        self.regain_share = float(regain_share)
        self.window_ns = int(window_ns)
        self._wall, self._cpu = wall_ns, cpu_ns
        self._set_fifo, self._set_normal, self._add_nice = set_fifo, set_normal, add_nice
        self._set_nice_of = set_nice_of
        self._set_fifo_of, self._set_normal_of, self._cpu_of = set_fifo_of, set_normal_of, cpu_of
        self._followers = followers
        self._followed: dict[int, int | None] = {}   # follower -> its CPU ns at the window's start
        self.fifo_allowed = False   # SCHED_FIFO was granted once: the governor may switch
        self.fifo = False           # under SCHED_FIFO now
        self.releases = 0           # times SCHED_FIFO was given up
        self.last_share = 0.0       # CPU share (of one core) over the last whole window
        self._busiest = "the thread"   # whose share that was: the thread's or a follower's
        self.label = "normal"
        self.nice: int | None = None   # the nice value taken on entry (None: left as it was)
        self._w0 = self._c0 = 0

    def enter(self) -> None:
        """Take the priority on the calling thread: SCHED_FIFO if real-time and allowed, else nice."""
        self.nice = None
        if self.realtime and self.rt_priority > 0 and hasattr(os, "sched_setscheduler"):
            try:
                self._set_fifo(self.rt_priority)
                self.fifo_allowed = self.fifo = True
            except (OSError, AttributeError):
                pass
        if not self.fifo and self.nice_increment:
            try:
                self.nice = self._add_nice(self.nice_increment)
                self.label = f"nice {self.nice}"
            except (OSError, AttributeError):
                pass
        self._w0, self._c0 = self._wall(), self._cpu()
        self._relabel()

    def follow(self, tids) -> None:
        """Give the threads `tids` (native ids) that compute for this one while it waits (the
        bank's workers) this thread's policy, so they compete as it does: SCHED_FIFO at its
        priority while it holds it, else the nice value taken on entry (none: left as they are).
        Threads already followed are left alone (:meth:`update` moves them with this one)."""
        for tid in tids:
            if tid in self._followed:
                continue
            self._followed[tid] = self._cpu_of(tid)
            try:
                if self.fifo:
                    self._set_fifo_of(tid, self.rt_priority)
                elif self.nice is not None:
                    self._set_nice_of(tid, self.nice)
            except (OSError, AttributeError):
                pass

    def leave(self) -> None:
        """The thread ends: its followers, which outlive it (a process's bank workers), go back
        to the normal scheduler if they were given SCHED_FIFO, and are followed no longer."""
        if self.fifo_allowed:
            self._move_followers(False)
        self._followed.clear()

    def _followers_share(self, window_ns: int) -> float:
        """The largest CPU share of a followed thread over the window that ends now."""
        top = 0.0
        for tid, c0 in list(self._followed.items()):
            c1 = self._cpu_of(tid)
            self._followed[tid] = c1
            if c0 is not None and c1 is not None and window_ns > 0:
                top = max(top, (c1 - c0) / window_ns)
        return top

    def _move_followers(self, fifo: bool) -> None:
        for tid in list(self._followed):
            try:
                if fifo:
                    self._set_fifo_of(tid, self.rt_priority)
                else:
                    self._set_normal_of(tid)
            except (OSError, AttributeError):   # the thread ended
                self._followed.pop(tid, None)

    def update(self, now_ns: int | None = None) -> None:
        """At the end of each window: compare the CPU time of the thread and of each follower
        with the window (the busiest counts) and switch the group if the rule says so; then give
        the `followers` started since the last window the policy in force."""
        now = self._wall() if now_ns is None else now_ns
        if now - self._w0 < self.window_ns:
            return
        if not self.fifo_allowed:
            self._w0 = now
            self.follow(self._followers())
            return
        cpu = self._cpu()
        share = (cpu - self._c0) / (now - self._w0)
        worker = self._followers_share(now - self._w0)
        self.last_share = max(share, worker)
        self._busiest = "the thread" if share >= worker else "a worker it waits for"
        self._w0, self._c0 = now, cpu
        try:
            if self.fifo and self.last_share > self.release_share:
                self._set_normal()
                self.fifo = False
                self.releases += 1
                self._move_followers(False)
            elif not self.fifo and self.last_share < self.regain_share:
                self._set_fifo(self.rt_priority)
                self.fifo = True
                self._move_followers(True)
        except (OSError, AttributeError):   # permission withdrawn: stay where we are
            self.fifo_allowed = False
        self.follow(self._followers())
        self._relabel()

    def _relabel(self) -> None:
        if not self.fifo_allowed:
            return
        if self.fifo:
            self.label = f"SCHED_FIFO {self.rt_priority}"
        else:
            self.label = (f"normal (SCHED_FIFO {self.rt_priority} released: {self._busiest} "
                          f"used {self.last_share:.0%} of a core)")
