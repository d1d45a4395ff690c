"""The live observer's ROS-free parts: parsing a measurement message, the sink's release rule,
the output layouts and the estimator status of /diagnostics."""
import math

import numpy as np
import pytest

from dea_twin.config import resolve
from dea_twin.observer.filter import Observer, ObserverConfig
from dea_twin.observer.live import (ObserverSink, covariance_array, estimate_arrays,
                                    innovation_array, parse_measurement)
from dea_twin.runtime import diagnostics as D
from dea_twin.runtime.sinks import AppliedInput, PublishedMessage, RunInfo

RP = resolve("vhb4910")
DT_NS = 100_000


def test_parse_measurement_single_and_bank():
    assert parse_measurement(["x", "stretch"], [1.0, 3.1], 5) == ([(0, 5, 3.1, "stretch")], None)
    # self-sensing: the capacitance in place of or beside the stretch (stretch first)
    assert parse_measurement(["capacitance"], [3.3e-10], 5) == ([(0, 5, 3.3e-10, "capacitance")],
                                                                None)
    assert parse_measurement(["capacitance", "stretch"], [3.3e-10, 3.1], 5) == (
        [(0, 5, 3.1, "stretch"), (0, 5, 3.3e-10, "capacitance")], None)
    assert parse_measurement(["x"], [1.0], 5) == ([], "no_stretch")
    assert parse_measurement(["stretch", "x"], [1.0], 5) == ([], "bad_length")
    assert parse_measurement(["stretch"], [1.0], 0) == ([], "no_stamp")
    got, why = parse_measurement(["b/stretch", "a/stretch", "c/stretch", "b/stretch"],
                                 [2.0, 1.0, 9.0, 7.0], 5, ("a", "b"))
    assert why is None and sorted(got) == [(0, 5, 1.0, "stretch"), (1, 5, 2.0, "stretch")]
    got, why = parse_measurement(["b/capacitance", "a/stretch", "b/stretch"],
                                 [4e-10, 1.0, 2.0], 5, ("a", "b"))
    assert why is None and got == [(1, 5, 4e-10, "capacitance"), (0, 5, 1.0, "stretch"),
                                   (1, 5, 2.0, "stretch")]
    nan = parse_measurement(["stretch"], [math.nan], 5)[0][0][2]
    assert math.isnan(nan)   # passed on: the filter refuses and counts it


def _state(topic, k):
    class M:   # duck-typed JointState: only the stamp is read
        class header:
            class stamp:
                sec, nanosec = divmod(k * DT_NS, 1_000_000_000)
    return PublishedMessage(topic, "sensor_msgs/msg/JointState", M, 0)


def test_a_measurement_waits_for_the_twin_and_then_equals_the_filter():
    cfg = ObserverConfig()
    s = ObserverSink(cfg, hold_s=100.0)
    s.configure([RP.params], DT_NS * 1e-9, DT_NS)
    s.on_start(RunInfo({}, DT_NS, None, "", 0, 0, "n", "/", "lockstep", False, 0,
                       {"state": "/state"}))
    s.on_applied(AppliedInput(0, 1000.0, "start"))
    assert s.submit(["stretch"], [3.01], 50 * DT_NS) == 1
    assert s.step() is None                      # the twin has not reached step 50
    s.on_published(_state("/other", 100))
    assert s.step() is None                      # another topic says nothing
    s.on_applied(AppliedInput(30, 2500.0, "command"))   # came before the state of step 60
    s.on_published(_state("/state", 60))
    b = s.step()
    ref = Observer(RP.params, DT_NS * 1e-9, dt_ns=DT_NS, config=cfg)
    ref.add_input(0, 1000.0)
    ref.add_input(30, 2500.0)
    want = ref.process(50 * DT_NS, 3.01)
    assert [r[1].innovation_row() for r in b.rows] == [want.innovation_row()]
    (dims, data) = innovation_array(b.rows, False)
    assert dims == (("measurement", 1, 3), ("innovation,variance,nis", 3, 3))
    assert data == want.innovation_row()
    stamp, names, pos, vel, eff = estimate_arrays(b.estimates)
    assert stamp == 50 * DT_NS and names == ["stretch", "xi_1", "xi_2", "xi_3"]
    assert pos == ref.estimate().position.tolist()
    dims, data = covariance_array(b.estimates, False)
    assert dims == (("state", 8, 64), ("state", 8, 8)) and len(data) == 64
    # a stamp far ahead of the twin (a wrong clock) is refused, not integrated to
    s.submit(["stretch"], [3.0], 10**9 * DT_NS)
    s.hold_ns = 0
    assert s.step() is None and s.refused[0]["future_stamp"] == 1


def test_observer_status_levels():
    assert D.observer_status("n: estimator", "hw", None).level == D.STALE
    obs = Observer(RP.params, 1e-4, config=ObserverConfig())
    h = obs.health(0)
    h.update(refused_messages={"no_stretch": 0, "ignored_inactive": 3})
    st = D.observer_status("n: estimator", "hw", h)
    assert st.level == D.WARN and st.message == "no measurement taken yet"
    obs.process(100 * 100_000, float(obs.estimate().position[0]))
    h = obs.health(100 * 100_000)
    h.update(refused_messages={"no_stretch": 0})
    assert D.observer_status("n", "hw", h).message == "tracking"
    prev = h
    h = dict(h, refused_messages={"no_stretch": 2})
    st = D.observer_status("n", "hw", h, previous=prev)
    assert st.level == D.WARN and "refused 2" in st.message and st.as_dict()["no_stretch"] == "2"
    err = dict(h, mismatch="ERROR", mismatch_level=2, mismatch_since_ns=3_000_000_000,
               mismatch_error_since_ns=3_500_000_000, nis_window_mean=4.0)
    st = D.observer_status("n", "hw", err, previous=h, epoch_ns=1_000_000_000)
    assert st.level == D.ERROR and "since t = 2.500 s" in st.message
    assert st.as_dict()["mismatch_since_s"] == "2"
    assert np.isfinite(float(st.as_dict()["nis_bound_error"]))


def _released_sink(max_pass_s: float, n: int) -> ObserverSink:
    """A sink holding `n` measurements the twin has already passed (all releasable now)."""
    s = ObserverSink(ObserverConfig(), hold_s=100.0, max_pass_s=max_pass_s)
    s.configure([RP.params], DT_NS * 1e-9, DT_NS)
    s.on_start(RunInfo({}, DT_NS, None, "", 0, 0, "n", "/", "lockstep", False, 0,
                       {"state": "/state"}))
    s.on_applied(AppliedInput(0, 1000.0, "start"))
    s.on_applied(AppliedInput(120, 3000.0, "command"))
    for j in range(n):
        assert s.submit(["stretch"], [3.0 + 1e-3 * j], (10 + 10 * j) * DT_NS) == 1
    s.on_published(_state("/state", 10 + 10 * n))
    return s


def test_a_pass_is_bounded_so_that_a_lagging_estimator_still_publishes_as_it_goes():
    """One pass takes at most `max_pass_s` of filtering (here 0: one measurement a pass); the
    rows and the estimates are those of a single pass over all of them, bit for bit."""
    one = _released_sink(100.0, 12).step()
    s = _released_sink(0.0, 12)
    passes = []
    while (b := s.step()) is not None:
        passes.append(b)
    assert [len(b.rows) for b in passes] == [1] * 12
    assert [r[1].innovation_row() for b in passes for r in b.rows] == \
        [r[1].innovation_row() for r in one.rows]
    assert estimate_arrays(passes[-1].estimates) == estimate_arrays(one.estimates)
    assert [estimate_arrays(b.estimates)[0] for b in passes] == [(10 + 10 * j) * DT_NS
                                                                 for j in range(12)]


def test_a_pass_never_takes_what_arrives_while_it_runs():
    """Measurements that keep arriving faster than the filter takes them (a slow machine) used to
    keep one pass going for the whole run: it ends with those queued when it began."""
    s = _released_sink(100.0, 3)
    obs = s.observers[0]
    real = obs.process
    arrived = []

    def process_and_one_more_arrives(t, v, kind="stretch"):
        arrived.append(s.submit(["stretch"], [3.0], t + 10 * DT_NS))
        return real(t, v, kind)
    obs.process = process_and_one_more_arrives
    b = s.step()
    assert len(b.rows) == 3 and arrived == [1, 1, 1] and len(s._meas) == 3


def test_the_demo_figures_compare_the_open_loop_twin_at_every_shared_plant_sample():
    """The open-loop figure takes every plant sample of the window that a received state shares,
    not only the estimates' stamps (an estimator behind the plant publishes one estimate per pass;
    here no estimate stamp has a state, which used to leave the figure out)."""
    from dea_twin.node.observe_demo import analyse
    ms = 1_000_000
    truth = {t * ms: ([3.0 + 1e-3 * t, 0.0, 0.0, 0.0, 0.0], {}) for t in range(0, 4000, 5)}
    state = [(t * ms, 3.0 + 1e-3 * t + 0.01) for t in range(0, 4000, 10) if t % 30]   # some lost
    est = [(t * ms, [], np.array([3.0 + 1e-3 * t, 0, 0, 0])) for t in range(5, 4000, 30)]
    cov = [np.eye(8).ravel() * 1e-6 for _ in est]
    fig = analyse(est, cov, truth, state, estimate_params=(), drift_stamp_ns=2000 * ms, epoch_ns=0)
    assert not {t for t, *_ in est} & {t for t, _ in state}
    for label, lo, hi in (("before_drift", 0, 2000), ("after_drift", 2500, 4000)):
        d = fig[label]
        want = [t for t in range(lo, hi, 10) if t % 30]
        assert d["open_loop_n"] == len(want)
        assert d["open_loop_lambda_rms_error"] == pytest.approx(0.01, rel=1e-9)
        assert d["lambda_rms_error"] == 0.0


def test_the_sink_takes_capacitance_beside_and_in_place_of_stretch():
    """Self-sensing through the node's sink: the entries by name, the same rows as the filter."""
    cfg = ObserverConfig(estimate_params=("mu_alpha_scale",))
    s = ObserverSink(cfg, hold_s=100.0)
    s.configure([RP.params], DT_NS * 1e-9, DT_NS)
    s.on_start(RunInfo({}, DT_NS, None, "", 0, 0, "n", "/", "lockstep", False, 0,
                       {"state": "/state"}))
    s.on_applied(AppliedInput(0, 2000.0, "start"))
    assert s.submit(["capacitance", "stretch"], [3.40e-10, 3.02], 20 * DT_NS) == 2
    assert s.submit(["capacitance"], [3.45e-10], 40 * DT_NS) == 1
    assert s.submit(["force"], [1.0], 50 * DT_NS) == 0
    s.on_published(_state("/state", 60))
    b = s.step()
    ref = Observer(RP.params, DT_NS * 1e-9, dt_ns=DT_NS, config=cfg)
    ref.add_input(0, 2000.0)
    want = [ref.process(20 * DT_NS, 3.02), ref.process(20 * DT_NS, 3.40e-10, "capacitance"),
            ref.process(40 * DT_NS, 3.45e-10, "capacitance")]
    assert [vars(r[1]) for r in b.rows] == [vars(w) for w in want]
    assert [r[1].kind for r in b.rows] == ["stretch", "capacitance", "capacitance"]
    assert all(r[1].status == "accepted" for r in b.rows)
    assert s.refused[0]["no_stretch"] == 1
