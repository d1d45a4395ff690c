"""The command input's rules without ROS: verdicts, submission, counters (runtime/commands.py)
and the ``joint_commands`` counts (runtime/joints.JointInput)."""
from __future__ import annotations

import math
import threading

from dea_twin.runtime import diagnostics as diag
from dea_twin.runtime.commands import CommandInput, Counters
from dea_twin.runtime.joints import JOINT_COUNTERS, JointCommand, JointInput
from support.runtime_fakes import FakeEngine


def _input(n=1, engine=None, limit=5000.0, allow_negative=False):
    eng = FakeEngine() if engine is None else engine
    keys = diag.BANK_COUNTERS if n > 1 else diag.COUNTERS
    return CommandInput(keys, n, limits=lambda: (limit, allow_negative), engine=lambda: eng), eng


def _period(ci, i=0):
    return {k: v for k, v in ci.counters.period[i].items() if v}


def test_counters_keep_totals_across_periods_and_reset_per_actuator():
    c = Counters(("a", "b"), n=2)
    c.add("a")
    c.add("b", 1, n=3)
    totals, period = c.take_period()
    assert totals == period == [{"a": 1, "b": 0}, {"a": 0, "b": 3}]
    c.add("a", 1)
    totals, period = c.take_period()
    assert totals == [{"a": 1, "b": 0}, {"a": 1, "b": 3}]
    assert period == [{"a": 0, "b": 0}, {"a": 1, "b": 0}]
    c.reset(1)
    assert c.totals == [{"a": 1, "b": 0}, {"a": 0, "b": 0}]
    c.reset()
    assert c.totals == [{"a": 0, "b": 0}] * 2


def test_counters_lose_no_count_under_concurrent_adds_and_period_ends():
    c = Counters(("n",))
    seen = []
    done = threading.Event()

    def add():
        for _ in range(20_000):
            c.add("n")

    def take():
        while not done.is_set():
            seen.append(c.take_period()[1][0]["n"])
    threads = [threading.Thread(target=add) for _ in range(3)]
    taker = threading.Thread(target=take)
    taker.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done.set()
    taker.join()
    seen.append(c.take_period()[1][0]["n"])
    assert sum(seen) == c.totals[0]["n"] == 60_000


def test_one_command_is_received_judged_submitted_and_counted():
    ci, eng = _input()
    assert ci.one(1000.0, 0, 7) == ("accepted", 1000.0)
    assert ci.one(6000.0, 0, 8) == ("clamped", 5000.0)
    assert ci.one(-1.0, 0, 9) == ("rejected_negative", None)
    assert ci.one(math.nan, 0, 10) == ("rejected_nonfinite", None)
    assert ci.one(None, 0, 11) == ("undecodable", None)
    assert eng.submitted == [(1000.0, 7, 0), (5000.0, 8, 0)]
    assert _period(ci) == {"received": 5, "accepted": 1, "clamped": 1, "rejected_negative": 1,
                           "rejected_nonfinite": 1, "undecodable": 1}


def test_a_passed_value_is_ignored_without_a_running_engine_and_dropped_on_a_full_queue():
    ci, _ = _input(engine=FakeEngine(running=False))
    assert ci.one(1000.0, 0, 1) == ("ignored_inactive", None)
    ci = CommandInput(diag.COUNTERS, 1, limits=lambda: (5000.0, False), engine=lambda: None)
    assert ci.one(1000.0, 0, 1) == ("ignored_inactive", None)
    full, eng = _input(engine=FakeEngine(accept=False))
    assert full.one(1000.0, 0, 1) == ("dropped_overflow", None) and eng.submitted == []
    assert _period(full) == {"received": 1, "dropped_overflow": 1}
    # a refused value never reaches the engine, running or not
    assert _input(engine=FakeEngine(running=False))[0].one(-5.0, 0, 1)[0] == "rejected_negative"


def test_limits_are_read_at_each_command():
    limits = [(5000.0, False)]
    ci = CommandInput(diag.COUNTERS, 1, limits=lambda: limits[0], engine=FakeEngine)
    assert ci.one(-100.0, 0, 0)[0] == "rejected_negative"
    limits[0] = (50.0, True)
    assert ci.one(-100.0, 0, 0) == ("clamped", -50.0)


def test_a_commands_vector_is_judged_entry_by_entry_or_refused_whole():
    ci, eng = _input(n=3)
    assert ci.vector([100.0, -1.0, 9000.0], 5) == (100.0, "accepted", 100.0)
    assert eng.submitted == [(100.0, 5, 0), (5000.0, 5, 2)]
    assert [_period(ci, i) for i in range(3)] == [
        {"received": 1, "accepted": 1}, {"received": 1, "rejected_negative": 1},
        {"received": 1, "clamped": 1}]
    ci, eng = _input(n=3)
    assert ci.vector([7.0, 8.0], 5) == (7.0, "rejected_length", None)
    first = ci.vector([], 5)
    assert math.isnan(first[0]) and first[1:] == ("rejected_length", None)
    first = ci.vector(None, 5)
    assert math.isnan(first[0]) and first[1:] == ("undecodable", None)
    assert eng.submitted == []
    assert all(_period(ci, i) == {"received": 3, "rejected_length": 2, "undecodable": 1}
               for i in range(3))


def test_joint_commands_count_messages_and_judge_each_known_entry():
    ci, eng = _input(n=3)
    joints = JointInput(("left", "mid", "right"))
    ci.joint_targets(joints.take(JointCommand(targets=((2, 2500.0), (0, -3.0)),
                                              unknown=("elbow", "wrist"))), 4)
    ci.joint_targets(joints.take(JointCommand(refused="joint `mid` is named twice")), 5)
    assert eng.submitted == [(2500.0, 4, 2)]
    assert _period(ci, 2) == {"received": 1, "accepted": 1}
    assert _period(ci, 0) == {"received": 1, "rejected_negative": 1} and _period(ci, 1) == {}
    s = joints.status("n: joint_commands", "hw")
    v = s.as_dict()
    assert s.level == diag.WARN and s.message == "refused 1 message(s): joint `mid` is named twice"
    assert (v["messages"], v["applied"], v["refused"], v["unknown_names"]) == ("2", "1", "1", "2")
    assert v["last_unknown_names"] == "elbow, wrist" and v["joints"] == "left, mid, right"
    # the status ended the period: the next one counts from zero, the totals stay
    v = joints.status("n: joint_commands", "hw").as_dict()
    assert v["messages"] == "2" and all(v[k + "_period"] == "0" for k in JOINT_COUNTERS)
    joints.reset()
    v = joints.status("n: joint_commands", "hw").as_dict()
    assert v["messages"] == "0" and v["last_refusal"] == "" and v["last_unknown_names"] == ""


def test_counts_added_in_arrays_are_folded_in_when_read():
    import numpy as np
    c = Counters(("a", "b"), n=3)
    c.add_many([("a", np.arange(3)), ("b", np.array([2]))])
    c.add("a", 1)
    assert c.period == [{"a": 1, "b": 0}, {"a": 2, "b": 0}, {"a": 1, "b": 1}]
    c.add_many([("b", np.array([0, 2]))])
    c.reset(2)   # the other actuators' pending counts survive an actuator's reset
    assert c.totals == [{"a": 1, "b": 1}, {"a": 2, "b": 0}, {"a": 0, "b": 0}]
    c.add_many([("a", np.array([1]))])
    totals, period = c.take_period()
    assert totals[1] == {"a": 3, "b": 0} and period[1] == {"a": 3, "b": 0}
    assert c.period == [dict.fromkeys("ab", 0)] * 3


def test_one_key_per_actuator_at_once_counts_as_adding_them_one_by_one():
    import numpy as np
    keys = ("received", "a", "b", "c")
    rng = np.random.default_rng(7)
    at_once, one_by_one = Counters(keys, n=50), Counters(keys, n=50)
    for _ in range(4):
        names = list(rng.permutation(["a", "b", "c"])[:2])
        codes = rng.integers(0, len(names), 50).astype(np.int8)
        at_once.add_each(names, codes, also=("received",))
        for i, c in enumerate(codes.tolist()):
            one_by_one.add("received", i)
            one_by_one.add(names[c], i)
    assert at_once.period == one_by_one.period and at_once.totals == one_by_one.totals
    assert sum(sum(c.values()) for c in at_once.period) == 2 * 4 * 50


def test_a_commands_vector_that_passes_is_submitted_whole_or_not_at_all():
    ci, eng = _input(n=3, engine=FakeEngine(accept=False))
    assert ci.vector([100.0, -1.0, 9000.0], 5) == (100.0, "dropped_overflow", None)
    assert [_period(ci, i) for i in range(3)] == [
        {"received": 1, "dropped_overflow": 1}, {"received": 1, "rejected_negative": 1},
        {"received": 1, "dropped_overflow": 1}]
    ci, eng = _input(n=3, engine=FakeEngine(running=False))
    assert ci.vector([-1.0, 100.0, math.inf], 5) == (-1.0, "rejected_negative", None)
    assert [_period(ci, i) for i in range(3)] == [
        {"received": 1, "rejected_negative": 1}, {"received": 1, "ignored_inactive": 1},
        {"received": 1, "rejected_nonfinite": 1}]
    assert eng.submitted == []
