"""Rerun views: cycle logic, the live sink and `dea-twin view`, checked by reading the .rrd back."""
from __future__ import annotations

import math
import socket
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from dea_twin.cli import main as cli_main
from dea_twin.viz.cycles import PeriodDetector, PeriodEstimate, ViewState, decimate, detect_period
from dea_twin.viz.blueprint import EntityPaths
from dea_twin.viz.sink import RerunSink
from support.testbag import write_bag

SKIP = {"rerun.controls.RowId", "sim_time", "log_time"}


def read_rrd(path):
    """{(entity, component): (times_ns, values)} for temporal data, sorted by sim_time; statics apart."""
    temporal, static = {}, {}
    for c in RrdReader(str(path)).stream().to_chunks():
        rb = c.to_record_batch()
        names = rb.schema.names
        if "sim_time" not in names:
            for n in names:
                if n not in SKIP:
                    static[(c.entity_path, n)] = rb.column(n).to_pylist()
            continue
        t = rb.column("sim_time").cast(pa.int64()).to_numpy()
        for n in names:
            if n in SKIP:
                continue
            ts, vs = temporal.setdefault((c.entity_path, n), ([], []))
            ts.extend(t.tolist())
            vs.extend(rb.column(n).to_pylist())
    out = {}
    for k, (ts, vs) in temporal.items():
        o = np.argsort(np.array(ts), kind="stable")
        out[k] = (np.array(ts)[o], [vs[i] for i in o])
    return out, static


def scalars(data, entity):
    t, v = data[(entity, "Scalars:scalars")]
    return t, np.array([x[0] for x in v])


def ns(t_s):
    return np.round(np.asarray(t_s) * 1e9).astype(np.int64)


@pytest.fixture(scope="module")
def run():
    """A short sine-driven run of the twin (vhb4910, 1 Hz, 4 s sampled at 100 Hz)."""
    from dea_twin.config import resolve
    from dea_twin.model import stresses
    from dea_twin.signals import parse_waveform
    from dea_twin.simulate import simulate
    rp = resolve("vhb4910")
    tr = simulate(rp.params, parse_waveform("sine:offset=2000,amplitude=2000,freq=1"), 4.0, 1e-4, 0.01)
    S = np.array([stresses(y, u, rp.params) for y, u in zip(tr.y, tr.u_V)])
    return tr.t_s, tr.u_V, tr.y, S


# --- cycles ---------------------------------------------------------------------------------
def test_detect_period_sine_square_and_not_periodic():
    t = np.arange(0, 50, 0.01)
    est = detect_period(t, 2000 + 2000 * np.sin(2 * np.pi * 0.1 * t))
    assert est is not None and abs(est.period_s - 10.0) < 1e-9
    assert abs((est.t_ref_s / 10.0) - round(est.t_ref_s / 10.0)) < 1e-9  # starts on k·T
    sq = detect_period(t, np.where((t % 4) < 2, 4000.0, 0.0))
    assert sq is not None and abs(sq.period_s - 4.0) < 1e-9
    assert detect_period(t, np.full(t.size, 2000.0)) is None
    assert detect_period(t, np.where(t > 1, 2000.0, 0.0)) is None
    assert detect_period(t, np.sin(2 * np.pi * (0.05 + 0.05 * t) * t) * 1000) is None  # chirp
    with pytest.raises(ValueError, match="`t_s` and `u_V`"):
        detect_period(t, t[:-1])


def test_online_detector_confirms_after_two_equal_intervals():
    t = np.arange(0, 35, 0.01)
    d = PeriodDetector()
    found = d.update(t, 2000 + 2000 * np.sin(2 * np.pi * 0.1 * t))
    assert [round(c, 6) for c, _ in found] == [10.0, 20.0, 30.0]
    # the first downward crossing (at 5 s) comes while the mid level still moves: the
    # period is confirmed by the up intervals 10, 10 and the down interval 25 - 15
    assert [p for _, p in found] == [False, False, True]
    assert abs(d.period_s - 10.0) < 1e-9
    assert [round(c, 6) for c in d.down_crossings[1:]] == [15.0, 25.0]
    assert abs(d.down_crossings[0] - 25 / 6) < 1e-3  # mid 3000 V then: 2000 + 2000 sin = 3000


def test_viewstate_boundaries_strobe_and_loops_do_not_depend_on_chunking():
    t = np.arange(0, 3.005, 0.01)
    u = 2000 + 2000 * np.sin(2 * np.pi * t)
    lam = 3 + 0.1 * np.sin(2 * np.pi * t - 0.4)
    dl = 0.2 * np.pi * np.cos(2 * np.pi * t - 0.4)
    results = []
    for chunk in (1, 7, t.size):
        vs = ViewState(PeriodEstimate(1.0), trail_s=0.5, max_points=1000)
        bs = []
        for a in range(0, t.size, chunk):
            bs += vs.push(t[a:a + chunk], u[a:a + chunk], lam[a:a + chunk], dl[a:a + chunk])
        results.append((bs, vs.frame()))
    for bs, fr in results:
        assert [b.t_s for b in bs] == [0.0, 1.0, 2.0, 3.0]
        for b in bs:  # cycle starts fall on samples: the strobe point is that sample, exactly
            i = int(round(b.t_s / 0.01))
            assert b.point.tolist() == [b.t_s, u[i], lam[i], dl[i]]
        # the previous loop runs from one start to the next, and closes the cycle
        prev = bs[2].previous
        assert prev.shape == (101, 2)
        assert np.array_equal(prev, np.column_stack([u[100:201], lam[100:201]]))
        assert np.array_equal(fr.trail, np.column_stack([lam, dl])[t >= t[-1] - 0.5])
        assert np.array_equal(fr.state, [lam[-1], dl[-1]])
    for (b1, f1), (b2, f2) in zip(results, results[1:]):
        assert all(np.array_equal(x.previous, y.previous) for x, y in zip(b1, b2))
        assert np.array_equal(f1.current, f2.current) and np.array_equal(f1.trail, f2.trail)


def test_viewstate_skips_bad_samples_and_checks_arguments():
    vs = ViewState(None)
    assert vs.push([0.0, math.nan, 0.1, 0.05], [0, 0, 0, 0], [3, 3, 3, 3], [0, 0, 0, 0]) == []
    assert vs.rows[:, 0].tolist() == [0.0, 0.1]  # NaN and out-of-order rows are left out
    with pytest.raises(ValueError, match="`trail_s`"):
        ViewState(None, trail_s=0.0)
    with pytest.raises(ValueError, match="`period_s`"):
        PeriodEstimate(-1.0)
    assert decimate(np.arange(20.0).reshape(10, 2), 4)[[0, -1]].tolist() == [[0, 1], [18, 19]]


# --- live sink ------------------------------------------------------------------------------
def test_live_sink_rrd_holds_what_was_fed(tmp_path, run):
    t, u, y, S = run
    out = tmp_path / "live.rrd"
    with RerunSink(save_path=out, root="/dea7", period_s=1.0, rate_hz=200.0, trail_s=0.5,
                   max_points=1000) as sink:
        assert sink.wait_ready(10.0)
        for i in range(t.size):
            sink.feed_sample(t[i], u[i], y[i], stresses=S[i])
            if i == 150:
                assert sink.flush(10.0)  # a flush mid-run logs what is queued
        sink.feed_diagnostics(1.5, 1, "slow", real_time_factor=0.8, values={"overruns": 3})
        sink.feed_diagnostics(2.5, 0, "ok", real_time_factor=250.0)
    assert sink.dropped == 0 and sink.logged == t.size and sink.problems == []
    data, static = read_rrd(out)
    p = EntityPaths("/dea7")
    for path, col in ((p.voltage, u), (p.stretch, y[:, 0]), (p.stretch_rate, y[:, 1]),
                      (p.xi(1), y[:, 2]), (p.xi(2), y[:, 3]), (p.xi(3), y[:, 4]),
                      (p.stress_of("branch_2"), S[:, 2])):
        ts, vs = scalars(data, path)
        assert np.array_equal(ts, ns(t)) and np.array_equal(vs, col), path
    # stroboscopic points at t = 0, 1, 2, 3, 4 s: the samples there (Points2D are float32)
    ts, sets = data[(p.poincare_points, "Points2D:positions")]
    assert ts.tolist() == [0, 1_000_000_000, 2_000_000_000, 3_000_000_000, 4_000_000_000]
    idx = [0, 100, 200, 300, 400]
    want = np.column_stack([y[idx, 0], y[idx, 1]]).astype(np.float32)
    assert np.array_equal(np.array(sets[-1], dtype=np.float32), want)
    # the previous loop logged at t = 3 s is cycle [2, 3] s in (U, λ)
    ts, loops = data[(p.hysteresis_previous, "LineStrips2D:strips")]
    k = ts.tolist().index(3_000_000_000)
    want = np.column_stack([u[200:301], y[200:301, 0]]).astype(np.float32)
    assert np.array_equal(np.array(loops[k][0], dtype=np.float32), want)
    # the current point of the last frame is the last sample
    ts, pts = data[(p.phase_state, "Points2D:positions")]
    assert ts[-1] == ns(t[-1]) and np.array_equal(np.float32(pts[-1][0]), np.float32(y[-1, :2]))
    ts, trail = data[(p.phase_trail, "LineStrips2D:strips")]
    assert np.array_equal(np.array(trail[-1][0], np.float32),
                          y[t >= t[-1] - 0.5][:, :2].astype(np.float32))
    # display scale: a Transform3D on the 2-D entities, y flipped
    ts, sc = data[(p.phase_state, "Transform3D:scale")]
    assert sc[0][0][1] < 0 < sc[0][0][0]
    # diagnostics
    assert scalars(data, p.level)[1].tolist() == [1.0, 0.0]
    assert scalars(data, p.real_time_factor)[1].tolist() == [0.8, 250.0]
    ts, txt = data[(p.diagnostics_log, "TextLog:text")]
    assert ts.tolist() == [1_500_000_000, 2_500_000_000] and "overruns=3" in txt[0][0]
    assert data[(p.diagnostics_log, "TextLog:level")][1][0] == ["WARN"]
    assert (p.stretch, "SeriesLines:names") in static
    reader = RrdReader(str(out))
    assert len(reader.blueprints()) == 1
    assert reader.recordings()[0].application_id == "dea_twin"


def test_queue_drops_oldest_and_counts(tmp_path):
    out = tmp_path / "q.rrd"
    sink = RerunSink(save_path=out, queue_size=5, start=False, period_s=None)
    for i in range(8):
        assert sink.feed_sample(0.01 * i, 100.0 * i, [3.0 + i, 0.0, 3.0, 3.0, 3.0])
    assert (sink.fed, sink.dropped) == (8, 3)
    sink.start()
    sink.close()
    assert sink.logged == 5 and not sink.feed_sample(1.0, 0.0, [3, 0, 3, 3, 3])
    data, _ = read_rrd(out)
    ts, vs = scalars(data, "/dea/series/stretch")
    assert vs.tolist() == [6.0, 7.0, 8.0, 9.0, 10.0] and ts.tolist() == ns(0.01 * np.arange(3, 8)).tolist()


def test_bad_feed_values_are_reported_once_and_do_not_raise(tmp_path):
    msgs = []
    with RerunSink(save_path=tmp_path / "b.rrd", report=msgs.append) as sink:
        sink.feed_sample(0.0, 1.0, [3.0, 0.0])  # too short: checked by the worker
        sink.feed_sample(0.01, "x", [3.0, 0, 3, 3, 3])
        assert not sink.feed_sample(0.02, 1.0, 3.0)  # not a sequence: refused at once
        assert not sink.feed_samples([0.0, 0.1], [1.0], [[3, 0, 3, 3, 3]] * 2)
        assert sink.feed_sample(0.03, 1.0, np.array([3.0, 0, 3, 3, 3]))
        assert sink.flush(10.0)
        sink.feed_sample(0.04, 1.0, [3.0])
    assert sink.logged == 1
    assert len(msgs) == 2 and "sample was ignored" in msgs[0] and "block" in msgs[1]
    with pytest.raises(ValueError, match="`rate_hz`"):
        RerunSink(rate_hz=0, start=False)


def test_no_viewer_is_reported_once_and_the_sink_keeps_going(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    msgs = []
    out = tmp_path / "s.rrd"
    with RerunSink(save_path=out, spawn=True, viewer_executable=str(tmp_path / "no-rerun"),
                   report=msgs.append) as sink:
        assert sink.wait_ready(10.0)  # the file sink opened
        for i in range(50):
            assert sink.feed_sample(0.01 * i, 0.0, [3.0, 0.0, 3.0, 3.0, 3.0])
    assert len(msgs) == 1 and "cannot spawn a viewer" in msgs[0] and "no-rerun" in msgs[0]
    assert scalars(read_rrd(out)[0], "/dea/series/stretch")[1].size == 50
    # a binary but no display: said once, and with nothing else selected the views are off
    msgs.clear()
    sink = RerunSink(spawn=True, viewer_executable=sys.executable, report=msgs.append)
    assert not sink.wait_ready(10.0)
    assert sink.feed_sample(0.0, 0.0, [3.0, 0.0, 3.0, 3.0, 3.0])
    sink.close()
    assert "no display" in msgs[0] and "views are off" in msgs[1] and len(msgs) == 2


def test_port_in_use_is_reported_and_the_file_is_still_written(tmp_path):
    msgs = []
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with RerunSink(save_path=tmp_path / "p.rrd", serve=True, grpc_port=port,
                       report=msgs.append) as sink:
            assert sink.wait_ready(10.0)
            sink.feed_sample(0.0, 0.0, [3.0, 0.0, 3.0, 3.0, 3.0])
    assert len(msgs) == 1 and f"127.0.0.1:{port}" in msgs[0] and "in use" in msgs[0]
    assert sink.opened.grpc_url is None and sink.opened.sinks == [f"file {tmp_path / 'p.rrd'}"]


def test_serve_on_a_free_port_gives_a_loopback_url(tmp_path):
    with RerunSink(serve=True, grpc_port=0) as sink:
        assert sink.wait_ready(10.0)
        url = sink.opened.grpc_url
        assert url.startswith("rerun+http://127.0.0.1:") and url.endswith("/proxy")
        port = int(url.rsplit(":", 1)[1].split("/")[0])
        with socket.create_connection(("127.0.0.1", port), timeout=5):  # it listens, on loopback
            pass
        sink.feed_sample(0.0, 0.0, [3.0, 0.0, 3.0, 3.0, 3.0])
    assert sink.problems == []


# --- dea-twin view --------------------------------------------------------------------------
def test_view_bag_matches_the_bag(tmp_path, run, capsys):
    t, u, y, S = run
    bag = tmp_path / "run.mcap"
    epoch = 1_797_000_000_000_000_000  # wall-clock stamps, and a recorder on another clock
    write_bag(bag, t, u, y, stresses=S, namespace="/dea1", cmd_every=1, stamp_offset_ns=epoch,
              log_offset_ns=123_456_789,
              diagnostics=[(0.5, 0, "dea1: integrator", "ok", {"real_time_factor": "310.5"}),
                           (2.0, 2, "dea1: integrator", "locked", {"rtf": "1.0"})])
    out = tmp_path / "run.rrd"
    assert cli_main(["view", str(bag), "-o", str(out), "--trail", "0.5"]) == 0
    err = capsys.readouterr().err
    assert "period 1 s" in err and f"rerun {out}" in err
    data, _ = read_rrd(out)
    p = EntityPaths("/dea1")
    ts, lam = scalars(data, p.stretch)
    assert np.array_equal(ts, ns(t)) and np.array_equal(lam, y[:, 0])
    assert np.array_equal(scalars(data, p.stretch_rate)[1], y[:, 1])
    assert np.array_equal(scalars(data, p.xi(3))[1], y[:, 4])
    assert np.array_equal(scalars(data, p.voltage)[1], u)
    assert np.array_equal(scalars(data, p.stress_of("electrostatic"))[1], S[:, 0])
    ts, sets = data[(p.poincare_points, "Points2D:positions")]
    assert len(sets[-1]) == 5 and np.array_equal(
        np.array(sets[-1], np.float32), y[[0, 100, 200, 300, 400], :2].astype(np.float32))
    assert scalars(data, p.level)[1].tolist() == [0.0, 2.0]
    ts, rtf = scalars(data, p.real_time_factor)
    assert rtf.tolist() == [310.5, 1.0] and ts.tolist() == [500_000_000, 2_000_000_000]
    assert len(RrdReader(str(out)).blueprints()) == 1


def test_view_default_output_and_given_period(tmp_path, run, capsys):
    t, u, y, _ = run
    bag = tmp_path / "b.mcap"
    write_bag(bag, t, u, y, cmd_every=10)
    assert cli_main(["view", str(bag), "--period", "2", "--t-ref", "1"]) == 0
    data, _ = read_rrd(tmp_path / "b.rrd")
    ts, _ = data[("/dea/poincare/points", "Points2D:positions")]
    assert ts.tolist() == [1_000_000_000, 3_000_000_000]
    assert "period 2 s" in capsys.readouterr().err


def test_bag_to_rrd_saves_beside_the_bag(tmp_path, run):
    from dea_twin.viz.bagview import BagError, bag_to_rrd
    t, u, y, _ = run
    bag = tmp_path / "demo.mcap"
    write_bag(bag, t, u, y)
    out, info = bag_to_rrd(bag)
    assert out == tmp_path / "demo.rrd" and info["rows"] == t.size and info["strobe_points"] == 5
    assert np.array_equal(scalars(read_rrd(out)[0], "/dea/series/stretch")[1], y[:, 0])
    with pytest.raises(BagError, match="overwrite"):
        bag_to_rrd(bag, bag)


def test_view_errors_exit_2_with_a_message(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file")
    assert cli_main(["view", str(tmp_path / "missing.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["view", str(bad)]) == 2
    assert "dea-twin view: error:" in capsys.readouterr().err
    bag = tmp_path / "two.mcap"
    t = np.arange(5) * 0.1
    y = np.tile([3.0, 0, 3, 3, 3], (5, 1))
    write_bag(bag, t, t * 0, y, namespace="/a")
    assert cli_main(["view", str(bag), "--namespace", "/b"]) == 2
    assert "matches none" in capsys.readouterr().err
    assert cli_main(["view", str(bag), "-o", str(bad / "o.rrd")]) == 2   # a file as folder
    assert "cannot create the folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli_main(["view", str(bag), "--period", "-1"])
    assert exc.value.code == 2


def test_viz_does_not_import_rclpy():
    code = ("import dea_twin.viz, dea_twin.viz.sink, dea_twin.viz.bagview, dea_twin.viz.commands, "
            "sys; assert 'rclpy' not in sys.modules, 'rclpy imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_view_uses_applied_input_and_the_epoch(tmp_path):
    epoch, dt_ns = 1_797_000_000_000_000_000, 100_000  # dt = 1e-4 s
    steps = np.arange(1, 10) * 100  # states every 100 steps, the first at step 100
    t = steps * 1e-4
    y = np.column_stack([3 + t, t, 3 + t, 3 + t, 3 + t])
    bag = tmp_path / "a.mcap"
    write_bag(bag, t, np.zeros(t.size), y, cmd_every=0, stamp_offset_ns=epoch,
              applied=(epoch, dt_ns, [(0, 1000.0, 1), (250, 3000.0, 0), (555, 0.0, 0)]))
    out = tmp_path / "a.rrd"
    assert cli_main(["view", str(bag), "-o", str(out)]) == 0
    data, _ = read_rrd(out)
    ts, u = scalars(data, "/dea/series/voltage")
    assert ts.tolist() == (steps * dt_ns).tolist()  # sim_time = stamp - epoch, not - first stamp
    assert u.tolist() == [1000.0, 1000.0, 3000.0, 3000.0, 3000.0, 0.0, 0.0, 0.0, 0.0]


def test_bulk_and_per_message_state_decoding_agree(tmp_path, run, monkeypatch):
    import dea_twin.viz.bagview as bv
    t, u, y, S = run
    bag = tmp_path / "c.mcap"
    write_bag(bag, t[:50], u[:50], y[:50], stresses=S[:50])
    bulk = bv.read_bag(bag)
    monkeypatch.setattr(bv, "decode_joint_states_bulk", lambda raw: None)
    single = bv.read_bag(bag)
    assert np.array_equal(bulk.y, y[:50]) and np.array_equal(bulk.stresses, S[:50])
    assert np.array_equal(single.y, bulk.y) and np.array_equal(single.stresses, bulk.stresses)
    assert np.array_equal(single.stamp_ns, bulk.stamp_ns)


def test_live_sink_detects_the_period_and_restarts_cycles_on_a_reset(tmp_path):
    t = np.arange(0, 3.5, 0.01)
    u = 2000 + 2000 * np.sin(2 * np.pi * t)
    y = np.column_stack([3 + 0.1 * np.sin(2 * np.pi * t), np.cos(2 * np.pi * t), 3 + 0 * t, 3 + 0 * t,
                         3 + 0 * t])
    out = tmp_path / "d.rrd"
    with RerunSink(save_path=out, rate_hz=1000.0) as sink:  # no period: found from the voltage
        sink.feed_samples(t, u, y)
        assert sink.flush(10.0)
        sink.feed_samples(t[:120], u[:120], y[:120])  # the twin was reset: time starts again
    assert sink.views.period_s is None and sink.views.n_boundaries == 1
    data, _ = read_rrd(out)
    ts, sets = data[("/dea/poincare/points", "Points2D:positions")]
    # upward crossings at 1, 2, 3 s; the down interval 1.5 -> 2.5 s confirms the period, so
    # 3 s is stroboscopic and 2 s (one period before) is reported again as one
    assert ts.tolist() == [2_000_000_000, 3_000_000_000] and [len(x) for x in sets] == [1, 2]
    assert np.allclose(sets[-1], [[3.0, 1.0], [3.0, 1.0]], atol=1e-6)
    ts, loops = data[("/dea/hysteresis/previous", "LineStrips2D:strips")]
    assert [round(x / 1e9, 6) for x in ts] == [1.0, 1.0, 2.0, 3.0]  # sorted by time: 1 s twice



def test_node_sink_adapter_feeds_the_views(tmp_path):
    from dea_twin.runtime import sinks as ns
    from dea_twin.viz.node_sink import RerunNodeSink
    out = tmp_path / "n.rrd"
    s = RerunNodeSink(save_path=out, rate_hz=100.0)
    s.on_start(ns.RunInfo(params={}, dt_ns=100_000, preset="vhb4910", version="x", epoch_ns=0,
                          start_wall_ns=0, node_name="dea_twin", namespace="/dea3", mode="realtime",
                          publish_clock=False, first_step=0))
    for k in range(50):
        s.on_sample(ns.Sample(k * 100, k * 0.01, 1000.0, (3.0 + k, 0.0, 3.0, 3.0, 3.0), (0.0,) * 5,
                              (1.0, 2.0, 3.0, 4.0), k * 10_000_000))
    s.on_diagnostics(ns.DiagnosticsRecord(0, 1, "slow", 0.9, {"overruns": "2"}))
    s.on_event(ns.RunEvent("reset", 4000, 0))
    s.close()
    data, _ = read_rrd(out)
    assert scalars(data, "/dea3/series/stretch")[1].tolist() == [3.0 + k for k in range(50)]
    ts, rtf = scalars(data, "/dea3/diagnostics/real_time_factor")
    assert ts.tolist() == [490_000_000] and rtf.tolist() == [0.9]  # at the latest sample's time
    ts, txt = data[("/dea3/diagnostics/log", "TextLog:text")]
    assert ts.tolist() == [0, 400_000_000, 490_000_000]
    assert [x[0] for x in txt] == ["start: dea_twin (realtime, dt 100000 ns, preset vhb4910)",
                                   "reset at step 4000", "[WARN] slow (overruns=2)"]


def _views(container):
    """(origin, name) of every view below `container`, depth first."""
    out = []
    for c in container.contents:
        out += _views(c) if not hasattr(c, "origin") else [(str(c.origin), str(c.name))]
    return out


def test_blueprint_has_one_view_per_output_channel_grouped_by_topic(monkeypatch):
    import rerun.blueprint as rrb

    from dea_twin.runtime import layout as L
    from dea_twin.viz.blueprint import default_blueprint
    cols = default_blueprint(EntityPaths("/dea1")).root_container.contents
    assert len(cols) == 4 and isinstance(cols[-1], rrb.Tabs)
    assert [str(t.name) for t in cols[-1].contents] == list(L.output_topics())
    elec = cols[-1].contents[list(L.output_topics()).index("electrical")]
    want = [(f"/dea1/{c.rerun_path}", c.label) for c in L.output_topics()["electrical"]]
    assert _views(elec) == want and len(want) == 7
    assert ("/dea1/electrical/capacitance", "capacitance [F]") in want
    assert ("/dea1/electrical/field", "field [V/m]") in want
    # the other views are not touched, and no output view holds more than one channel
    assert ("/dea1/series/voltage", "voltage U [V]") == _views(cols[0])[0]
    assert not any(o.startswith("/dea1/electrical") for c in cols[:3] for o, _ in _views(c))
    # a new channel on a new topic gets its own group and view, from the table alone
    row = L.Channel("probe", "K", "a probe", "thermal", "probe", "position",
                    lambda Y, F, U, PT: Y[:, 0], rerun="thermal/probe")
    monkeypatch.setattr(L, "CHANNELS", L.CHANNELS + (row,))
    tabs = default_blueprint(EntityPaths("/dea1")).root_container.contents[-1]
    assert [str(t.name) for t in tabs.contents][-1] == "thermal"
    assert _views(tabs.contents[-1]) == [("/dea1/thermal/probe", "probe [K]")]
    # only the topics asked for; none: the three columns alone
    tabs = default_blueprint(EntityPaths("/dea1"), outputs=("thermal",)).root_container.contents[-1]
    assert [str(t.name) for t in tabs.contents] == ["thermal"]
    assert len(default_blueprint(outputs=()).root_container.contents) == 3


def test_view_shows_the_output_topics_the_bag_recorded():
    from types import SimpleNamespace

    from dea_twin.viz.bank import view_layout
    base = dict(stresses=None, actuators=(), namespace="/dea", actuator=None)
    old = SimpleNamespace(**base, topics={"state": "/dea/state"}, outputs=None)
    assert len(view_layout(old)[2].root_container.contents) == 3        # no electrical: no column
    new = SimpleNamespace(**base, topics={"state": "/dea/state", "electrical": "/dea/electrical"},
                          outputs=np.zeros((1, 7)))
    cols = view_layout(new)[2].root_container.contents
    assert len(cols) == 4 and [str(t.name) for t in cols[-1].contents] == ["electrical"]
    assert _views(cols[-1])[0] == ("/dea/electrical/capacitance", "capacitance [F]")
