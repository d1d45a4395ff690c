"""The integration thread's priority gives up SCHED_FIFO while the thread needs more than its
release share of a core (half a core on one CPU, 0.85 on several), and takes it back once it
sleeps again (runtime/priority.py), driven by fake clocks."""
from __future__ import annotations

import os
import threading
import time

import pytest

from dea_twin.runtime.priority import ThreadPriority, rt_priority_from_env, shares_for

MS = 1_000_000


class FakeThread:
    """Clocks and scheduler calls of one thread, advanced by the test."""

    def __init__(self, *, fifo_permitted: bool = True) -> None:
        self.wall = 0
        self.cpu = 0
        self.permitted = fifo_permitted
        self.calls: list[str] = []
        self.nice = 0
        self.workers: list[int] = []          # the followers' native ids
        self.worker_cpu: dict[int, int] = {}  # and their CPU ns

    def run(self, wall_ms: float, share: float) -> None:
        self.wall += int(wall_ms * MS)
        self.cpu += int(wall_ms * MS * share)

    def set_fifo(self, prio: int) -> None:
        if not self.permitted:
            raise PermissionError("Operation not permitted")
        self.calls.append(f"fifo {prio}")

    def set_normal(self) -> None:
        self.calls.append("normal")

    def add_nice(self, inc: int) -> int:
        self.nice += inc
        return self.nice

    def work(self, tid: int, wall_ms: float, share: float) -> None:
        self.worker_cpu[tid] = self.worker_cpu.get(tid, 0) + int(wall_ms * MS * share)

    def governor(self, *, realtime: bool = True, rt_priority: int = 10,
                 nice_increment: int = -10, cpus: int = 1) -> ThreadPriority:
        release, regain = shares_for(cpus)      # the machine's own count is not the test's
        return ThreadPriority(realtime=realtime, rt_priority=rt_priority,
                              nice_increment=nice_increment, window_ns=500 * MS,
                              release_share=release, regain_share=regain,
                              wall_ns=lambda: self.wall, cpu_ns=lambda: self.cpu,
                              set_fifo=self.set_fifo, set_normal=self.set_normal,
                              add_nice=self.add_nice,
                              set_fifo_of=lambda tid, prio: self.calls.append(f"{tid} fifo {prio}"),
                              set_normal_of=lambda tid: self.calls.append(f"{tid} normal"),
                              set_nice_of=lambda tid, nice: self.calls.append(f"{tid} nice {nice}"),
                              cpu_of=self.worker_cpu.get, followers=lambda: tuple(self.workers))


def drive(th: FakeThread, g: ThreadPriority, wall_ms: float, share: float, step_ms: float = 2.0):
    """Run the thread for `wall_ms` at `share` of a core, updating every `step_ms` (one iteration)."""
    for _ in range(int(round(wall_ms / step_ms))):
        th.run(step_ms, share)
        g.update()


def test_a_thread_that_sleeps_keeps_sched_fifo():
    th = FakeThread()
    g = th.governor()
    g.enter()
    assert th.calls == ["fifo 10"] and g.label == "SCHED_FIFO 10"
    drive(th, g, 5000, 0.10)
    assert th.calls == ["fifo 10"] and g.fifo and g.releases == 0
    assert g.last_share == pytest.approx(0.10, abs=0.01)


def test_a_thread_that_cannot_keep_up_releases_sched_fifo_and_takes_it_back_when_it_sleeps():
    th = FakeThread()
    g = th.governor()
    g.enter()
    drive(th, g, 400, 1.0)          # under one window: no decision yet
    assert g.fifo
    drive(th, g, 200, 1.0)          # the first window ends above half a core
    assert not g.fifo and th.calls == ["fifo 10", "normal"] and g.releases == 1
    assert g.label == "normal (SCHED_FIFO 10 released: the thread used 100% of a core)"
    drive(th, g, 2000, 0.4)         # between the thresholds: stays normal (hysteresis)
    assert not g.fifo and th.calls == ["fifo 10", "normal"]
    drive(th, g, 1000, 0.1)         # a whole quiet window: SCHED_FIFO again
    assert g.fifo and th.calls == ["fifo 10", "normal", "fifo 10"]
    assert g.label == "SCHED_FIFO 10" and g.releases == 1
    drive(th, g, 2000, 0.4)         # between the thresholds under FIFO: stays FIFO
    assert g.fifo and g.releases == 1


def test_on_several_cpus_a_thread_that_sleeps_keeps_sched_fifo_at_0_7_of_a_core():
    """A bank of 300 at 500 Hz needs 0.6-0.7 of a core and keeps up; on a machine of several
    CPUs it keeps SCHED_FIFO there, gives it up above 0.85 and takes it back below 0.6."""
    assert shares_for(1) == (0.5, 0.25) and shares_for(2) == shares_for(16) == (0.85, 0.6)
    th = FakeThread()
    g = th.governor(cpus=2)
    g.enter()
    drive(th, g, 3000, 0.7)
    assert g.fifo and g.releases == 0 and th.calls == ["fifo 10"]
    drive(th, g, 1000, 0.95)        # cannot keep up: released
    assert not g.fifo and g.releases == 1
    drive(th, g, 2000, 0.7)         # between the thresholds: stays normal
    assert not g.fifo
    drive(th, g, 1000, 0.5)         # below 0.6 for a whole window: SCHED_FIFO again
    assert g.fifo and th.calls == ["fifo 10", "normal", "fifo 10"]
    # on one CPU the same 0.7 gives it up
    th1 = FakeThread()
    g1 = th1.governor(cpus=1)
    g1.enter()
    drive(th1, g1, 1000, 0.7)
    assert not g1.fifo and g1.releases == 1


def test_without_the_permission_the_thread_lowers_its_nice_value_and_never_switches():
    th = FakeThread(fifo_permitted=False)
    g = th.governor()
    g.enter()
    assert g.label == "nice -10" and not g.fifo_allowed
    drive(th, g, 3000, 1.0)
    assert th.calls == [] and g.label == "nice -10" and th.nice == -10


@pytest.mark.parametrize("kw", [dict(realtime=False), dict(rt_priority=0)])
def test_lockstep_or_rt_priority_0_never_asks_for_sched_fifo(kw):
    th = FakeThread()
    g = th.governor(**kw)
    g.enter()
    drive(th, g, 2000, 0.05)
    assert th.calls == [] and g.label == "nice -10"


def test_no_nice_increment_and_no_fifo_is_normal():
    th = FakeThread(fifo_permitted=False)
    g = th.governor(nice_increment=0)
    g.enter()
    assert g.label == "normal" and th.nice == 0


def test_a_withdrawn_permission_leaves_the_thread_where_it_is():
    th = FakeThread()
    g = th.governor()
    g.enter()
    drive(th, g, 600, 1.0)
    assert not g.fifo
    th.permitted = False
    drive(th, g, 2000, 0.0)          # wants FIFO back, may not: no exception, no more tries
    assert not g.fifo and not g.fifo_allowed and th.calls == ["fifo 10", "normal"]


def test_thresholds_must_make_a_hysteresis():
    with pytest.raises(ValueError, match="regain_share"):
        ThreadPriority(realtime=True, rt_priority=10, nice_increment=0,
                       release_share=0.3, regain_share=0.3)


@pytest.mark.parametrize("env,want", [({}, 10), ({"DEA_TWIN_RT_PRIORITY": "0"}, 0),
                                      ({"DEA_TWIN_RT_PRIORITY": "20"}, 20),
                                      ({"DEA_TWIN_RT_PRIORITY": "high"}, 0),
                                      ({"DEA_TWIN_RT_PRIORITY": "-3"}, 0)])
def test_rt_priority_from_env(env, want):
    assert rt_priority_from_env(env) == want


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler")
def test_on_a_real_thread_a_busy_loop_gives_sched_fifo_up():
    """The real system calls: a thread spinning under SCHED_FIFO (where permitted) is back under
    SCHED_OTHER within two windows; the process's other threads are never touched."""
    seen = {}

    def body():
        g = ThreadPriority(realtime=True, rt_priority=1, nice_increment=0, window_ns=50 * MS)
        g.enter()
        seen["allowed"] = g.fifo_allowed
        seen["before"] = os.sched_getscheduler(0)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end and (g.fifo or not g.fifo_allowed):
            g.update()
            if not g.fifo_allowed:
                break
        seen["after"] = os.sched_getscheduler(0)
        seen["label"] = g.label

    main_policy = os.sched_getscheduler(0)
    t = threading.Thread(target=body)
    t.start()
    t.join(5.0)
    assert not t.is_alive()
    assert os.sched_getscheduler(0) == main_policy
    if not seen["allowed"]:
        pytest.skip("this process may not use SCHED_FIFO (no CAP_SYS_NICE)")
    assert seen["before"] == os.SCHED_FIFO
    assert seen["after"] == os.SCHED_OTHER
    assert seen["label"].startswith("normal (SCHED_FIFO 1 released: the thread used")


def test_helper_threads_follow_the_nice_value_once():
    """`follow` lends the nice value taken on entry to the threads that compute for this one
    (the bank's workers), once each; without a nice value of its own (none asked for, or
    SCHED_FIFO taken instead) it lends nothing."""
    th = FakeThread(fifo_permitted=False)
    lent = []
    g = ThreadPriority(realtime=True, rt_priority=10, nice_increment=-10, window_ns=500 * MS,
                       wall_ns=lambda: th.wall, cpu_ns=lambda: th.cpu, set_fifo=th.set_fifo,
                       set_normal=th.set_normal, add_nice=th.add_nice,
                       set_nice_of=lambda tid, nice: lent.append((tid, nice)))
    g.enter()
    g.follow((11, 12))
    g.follow((11, 12, 13))
    assert lent == [(11, -10), (12, -10), (13, -10)]
    plain = ThreadPriority(realtime=True, rt_priority=10, nice_increment=0,
                           set_fifo=th.set_fifo, set_nice_of=lambda tid, nice: lent.append(tid))
    plain.enter()
    plain.follow((14,))
    fifo = ThreadPriority(realtime=True, rt_priority=10, nice_increment=-10,
                          set_fifo=lambda prio: None,
                          set_nice_of=lambda tid, nice: lent.append(tid),
                          set_fifo_of=lambda tid, prio: lent.append(("fifo", tid, prio)),
                          cpu_of=lambda tid: 0)
    fifo.enter()
    assert fifo.fifo and fifo.nice is None
    fifo.follow((15,))      # a thread under SCHED_FIFO lends SCHED_FIFO, not a nice value
    assert lent[-1] == ("fifo", 15, 10)


def test_followers_share_sched_fifo_and_the_busiest_of_the_group_decides():
    """The threads the integration thread waits for (a bank's workers) run under its policy, and
    any of them above the release share gives SCHED_FIFO up for the whole group."""
    th = FakeThread()
    g = th.governor(cpus=2)                  # release above 0.85, regain below 0.6
    g.enter()
    th.workers.append(21)                    # a worker starts: SCHED_FIFO at the window's end
    for _ in range(250):                     # 500 ms, the integration thread at 0.5, the worker 0.4
        th.run(2.0, 0.5)
        th.work(21, 2.0, 0.4)
        g.update()
    assert th.calls == ["fifo 10", "21 fifo 10"] and g.fifo
    for _ in range(250):                     # the worker alone above the release share
        th.run(2.0, 0.5)
        th.work(21, 2.0, 0.95)
        g.update()
    assert th.calls[2:] == ["normal", "21 normal"] and not g.fifo and g.releases == 1
    assert g.last_share == pytest.approx(0.95)
    th.workers.append(22)                    # started while released: the policy in force
    for _ in range(250):                     # the busiest at 0.55: the group takes it back
        th.run(2.0, 0.3)
        th.work(21, 2.0, 0.55)
        th.work(22, 2.0, 0.2)
        g.update()
    assert th.calls[4:] == ["fifo 10", "21 fifo 10", "22 fifo 10"] and g.fifo


def test_followers_outlive_the_thread_under_the_normal_scheduler():
    """A process's bank workers serve the next engine too: when the thread ends, the followers it
    gave SCHED_FIFO go back to the normal scheduler (a lockstep engine after it must not find a
    real-time worker), and a release says whose share it was."""
    th = FakeThread()
    g = th.governor(cpus=2)
    g.enter()
    th.workers.append(41)
    drive(th, g, 500, 0.5)
    assert th.calls == ["fifo 10", "41 fifo 10"]
    g.leave()
    assert th.calls[2:] == ["41 normal"] and not g._followed
    th2 = FakeThread()
    g2 = th2.governor(cpus=2)
    g2.enter()
    th2.workers.append(42)
    th2.worker_cpu[42] = 0
    for _ in range(250):
        th2.run(2.0, 0.5)
        g2.update()
    for _ in range(250):
        th2.run(2.0, 0.3)
        th2.work(42, 2.0, 0.9)
        g2.update()
    assert g2.label == "normal (SCHED_FIFO 10 released: a worker it waits for used 90% of a core)"
    g2.leave()
    assert th2.calls[-1] == "42 normal"


def test_a_follower_that_ended_is_dropped():
    th = FakeThread()
    gone = []

    def set_fifo_of(tid, prio):
        if tid in gone:
            raise ProcessLookupError(tid)
        th.calls.append(f"{tid} fifo {prio}")
    g = th.governor(cpus=2)
    g._set_fifo_of = set_fifo_of
    g._set_normal_of = lambda tid: (_ for _ in ()).throw(ProcessLookupError(tid))
    g.enter()
    th.workers.append(31)
    drive(th, g, 500, 0.5)
    assert th.calls == ["fifo 10", "31 fifo 10"]
    th.workers.clear()
    gone.append(31)
    drive(th, g, 500, 0.95)                  # released: the ended follower cannot be moved
    assert not g.fifo and 31 not in g._followed


def test_followers_started_later_get_the_nice_value_at_the_next_window():
    """`update` asks `followers` once per window (a thread without SCHED_FIFO, nice -10)."""
    th = FakeThread(fifo_permitted=False)
    lent, workers = [], []
    g = ThreadPriority(realtime=True, rt_priority=10, nice_increment=-10, window_ns=500 * MS,
                       wall_ns=lambda: th.wall, cpu_ns=lambda: th.cpu, set_fifo=th.set_fifo,
                       set_normal=th.set_normal, add_nice=th.add_nice,
                       set_nice_of=lambda tid, nice: lent.append((tid, nice)),
                       followers=lambda: tuple(workers))
    g.enter()
    drive(th, g, 600, 0.1)          # the first window ended at 500 ms
    assert lent == []
    workers.append(21)              # a worker starts at 600 ms
    drive(th, g, 300, 0.1)          # 900 ms: the second window still runs
    assert lent == []
    drive(th, g, 200, 0.1)          # it ended at 1000 ms
    assert lent == [(21, -10)]
    drive(th, g, 2000, 0.1)         # once only
    assert lent == [(21, -10)] and not g.fifo


def _lead_a_waiting_follower(leader) -> None:
    """Run `leader(follower_tid)` on a thread of its own while another thread waits (a bank
    worker between batches), both joined before this returns."""
    ready, done = threading.Event(), threading.Event()
    tid = {}

    def follower():
        tid["id"] = threading.get_native_id()
        ready.set()
        done.wait(10)

    f = threading.Thread(target=follower)
    f.start()
    try:
        assert ready.wait(10)
        t = threading.Thread(target=leader, args=(tid["id"],))
        t.start()
        t.join(10)
        assert not t.is_alive()
    finally:
        done.set()
        f.join(10)


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="no per-thread nice values")
def test_on_real_threads_a_follower_gets_the_nice_value():
    """The real system call on a waiting thread (a raised nice value: no permission needed)."""
    seen = {}

    def leader(tid):
        g = ThreadPriority(realtime=False, rt_priority=0, nice_increment=3)
        g.enter()
        g.follow((tid,))
        seen.update(nice=g.nice, follower=os.getpriority(os.PRIO_PROCESS, tid))

    _lead_a_waiting_follower(leader)
    assert seen["follower"] == seen["nice"] == os.getpriority(os.PRIO_PROCESS, 0) + 3


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler")
def test_on_real_threads_a_follower_shares_sched_fifo_and_gives_it_up_with_the_thread():
    """The real system calls: a waiting follower of a thread under SCHED_FIFO takes it, and is
    back under the normal scheduler once the thread, spinning, gave it up."""
    seen = {}

    def leader(tid):
        g = ThreadPriority(realtime=True, rt_priority=1, nice_increment=0, window_ns=50 * MS,
                           followers=lambda: (tid,))
        g.enter()
        seen["allowed"] = g.fifo_allowed
        g.follow((tid,))
        seen["with"] = os.sched_getscheduler(tid)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end and g.fifo:
            g.update()
        seen["after"] = os.sched_getscheduler(tid)

    _lead_a_waiting_follower(leader)
    if not seen["allowed"]:
        pytest.skip("this process may not use SCHED_FIFO (no CAP_SYS_NICE)")
    assert (seen["with"], seen["after"]) == (os.SCHED_FIFO, os.SCHED_OTHER)


def test_a_thread_of_another_process_is_never_touched():
    from dea_twin.runtime import priority
    with pytest.raises(ProcessLookupError):
        priority._set_fifo_of(1, 10)     # pid 1 is no thread of this process
    assert priority._cpu_ns_of(1) is None or os.getpid() == 1


def test_bank_workers_are_recorded_and_start_under_the_normal_scheduler():
    from dea_twin.bank.integrator import _pool, worker_thread_ids
    assert _pool(1).submit(threading.get_native_id).result(10) in worker_thread_ids()
    if hasattr(os, "sched_getscheduler"):
        assert _pool(1).submit(os.sched_getscheduler, 0).result(10) == os.SCHED_OTHER


def _os_name(tid: int) -> str:
    with open(f"/proc/self/task/{tid}/comm") as fh:
        return fh.read().strip()


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="thread names are read in /proc")
def test_the_nodes_threads_carry_their_names_in_the_operating_system():
    """top -H, ps -L and the bank-node benchmark tell the threads apart by these names."""
    from dea_twin.bank.integrator import _pool
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.runtime.engine import Engine
    from dea_twin.runtime.osthread import OS_NAME_BYTES, name_this_thread
    from dea_twin.runtime.sinks import SinkDispatcher
    seen = {}

    def named(name):
        seen["ok"] = name_this_thread(name)
        seen["name"] = _os_name(threading.get_native_id())

    t = threading.Thread(target=named, args=("bag-writer:a_long_bag_name.mcap",))
    t.start()
    t.join(10)
    assert seen == {"ok": True, "name": "bag-writer:a_long_bag_name.mcap"[:OS_NAME_BYTES]}
    assert _os_name(_pool(1).submit(threading.get_native_id).result(10)).startswith("dea_twin_bank")

    disp = SinkDispatcher([])
    disp.start()
    states = threading.Event()
    eng = Engine(FixedStepDP5(resolve("vhb4910").params, 1e-4), dt_ns=100_000, publish_stride=10,
                 epoch_ns=0, on_publish=lambda s: states.set(), dispatcher=disp, lockstep=True,
                 real_time_factor=0.0)
    eng.start()
    try:
        assert states.wait(30)
        assert _os_name(eng._thread.native_id) == "dea_twin-engine"
        t_end = time.monotonic() + 10.0   # the sinks thread names itself when it starts
        while _os_name(disp._thread.native_id) != "dea_twin-sinks" and time.monotonic() < t_end:
            time.sleep(0.01)
        assert _os_name(disp._thread.native_id) == "dea_twin-sinks"
    finally:
        eng.stop()
        disp.stop()
