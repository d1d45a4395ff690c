"""Rerun views: the drive's period from the recorded input, stroboscopic points in the .rrd, axes
of the 2-D views, `view` on cut-short bags, and `dea-twin screenshot`'s errors."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from dea_twin.cli import main as cli_main
from dea_twin.viz.axes import DISPLAY_H, DISPLAY_W, fit_box, format_tick, nice_ticks, visual_bounds
from dea_twin.viz.cycles import PeriodDetector, PeriodEstimate, ViewState, detect_period

SAMPLE = Path(__file__).resolve().parent.parent / "bags" / "paper_sine_1hz.mcap"


def positions(path, entity, component="Points2D:positions"):
    """(times_ns, [list of positions per row]) of one temporal component, sorted by time."""
    ts, vs = [], []
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        if component not in rb.schema.names or "sim_time" not in rb.schema.names:
            continue
        ts += rb.column("sim_time").cast("int64").to_pylist()
        vs += rb.column(component).to_pylist()
    o = np.argsort(ts, kind="stable")
    return [ts[i] for i in o], [vs[i] for i in o]


def static(path, entity, component):
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path == entity:
            rb = c.to_record_batch()
            if component in rb.schema.names and "sim_time" not in rb.schema.names:
                return rb.column(component).to_pylist()
    return None


# --- period of a recorded drive ------------------------------------------------------------
def test_a_three_cycle_drive_that_then_holds_is_periodic_over_its_span():
    # the sample bag's drive: 0 V, then a 1 Hz sine from its offset for 3 s, then held
    t = np.arange(0, 4.2, 0.002)
    u = np.where(t < 3.0, 2000 + 2000 * np.sin(2 * np.pi * t), 2000.0)
    u[0] = 0.0
    est = detect_period(t, u)
    assert est is not None and abs(est.period_s - 1.0) < 1e-3
    assert abs(est.t_ref_s) < 3e-3 and est.t_start_s <= 0.002 + 1e-12 and abs(est.t_end_s - 3.0) < 3e-3
    vs = ViewState(est)
    bs = vs.push(t, u, 3 + 0.1 * np.sin(2 * np.pi * t), np.cos(2 * np.pi * t))
    # the start of the drive and one cycle start per completed period, none after the drive
    assert [round(b.t_s, 2) for b in bs] == [0.0, 1.0, 2.0, 3.0] and all(b.periodic for b in bs)


def test_the_end_of_a_drive_falling_to_zero_is_left_out_and_chirps_stay_aperiodic():
    t = np.arange(0, 6, 0.002)
    u = np.where(t < 4.3, 2000 + 2000 * np.sin(2 * np.pi * 0.5 * t), 0.0)  # a timeout at 4.3 s
    est = detect_period(t, u)
    assert est is not None and abs(est.period_s - 2.0) < 2e-3 and est.t_end_s <= 4.3 + 1e-9
    chirp = np.sin(2 * np.pi * (0.05 + 0.05 * t) * t) * 1000
    assert detect_period(t, chirp) is None
    assert detect_period(t[t < 1.6], u[t < 1.6]) is None  # under two intervals: not yet a period


def test_change_points_of_the_applied_input_give_the_period():
    # a zero-order hold given by its changes (as the applied-input records are)
    k = np.arange(0, 1500)
    t = np.concatenate([[0.0], 0.0019 + k * 0.002])
    u = np.concatenate([[0.0], 2000 + 2000 * np.sin(2 * np.pi * k * 0.002)])
    est = detect_period(t, u)
    assert est is not None and abs(est.period_s - 1.0) < 1e-3 and abs(est.t_ref_s - 0.0019) < 1e-3


def test_online_detector_uses_both_directions_and_reports_the_start_before_confirmation():
    t = np.arange(0, 3.2, 0.002)
    u = np.where(t < 3.0, 2000 + 2000 * np.sin(2 * np.pi * t), 2000.0)
    vs = ViewState(None)
    bs = vs.push(t, u, 3 + 0 * t, 0 * t)
    assert [(round(b.t_s, 3), b.periodic, b.late) for b in bs] == [
        (1.0, False, False), (2.0, False, False), (2.0, True, True)]
    d = PeriodDetector()
    d.update(t, u)
    assert abs(d.period_s - 1.0) < 1e-3
    with pytest.raises(ValueError, match="drive span"):
        PeriodEstimate(1.0, 0.0, 0, 2.0, 1.0)


# --- axes ------------------------------------------------------------------------------------
def test_nice_ticks_boxes_and_labels():
    assert nice_ticks(0.03, 0.97).tolist() == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert format_tick(3.0500000001, 0.05) == "3.05" and format_tick(-1e-17, 0.5) == "0"
    assert format_tick(2000.0, 1000.0) == "2000"
    box = fit_box((3.0, -0.5), (3.2, 1.5))
    assert box.x0 < 3.0 and box.x1 > 3.2 and box.y0 < -0.5 and box.y1 > 1.5
    (sx, sy, _), (tx, ty, _) = box.transform()
    # the box maps onto the display rectangle, y up (negative down the screen)
    assert sx * box.x0 + tx == pytest.approx(0.0) and sx * box.x1 + tx == pytest.approx(DISPLAY_W)
    assert sy * box.y0 + ty == pytest.approx(0.0) and sy * box.y1 + ty == pytest.approx(-DISPLAY_H)
    pos, text = box.labels("λ", "dλ/dt")
    assert text[-2:] == ["λ", "dλ/dt"] and "3.10" in text and "0.5" in text
    xr, yr = visual_bounds()
    disp = np.column_stack([sx * pos[:, 0] + tx, sy * pos[:, 1] + ty])
    assert (disp[:, 0] > xr[0]).all() and (disp[:, 0] < xr[1]).all()  # every label is in view
    assert (disp[:, 1] > yr[0]).all() and (disp[:, 1] < yr[1]).all()
    one = fit_box((3.1, 0.2), (3.1, 0.2), min_span=(1e-3, 1e-3))  # a single point: a small box
    assert one.x1 - one.x0 == pytest.approx(1e-3 * 1.12) and one.x0 < 3.1 < one.x1


# --- the sample bag and the demo's run.rrd: stroboscopic points, axes ------------------------
@pytest.fixture(scope="module")
def sample_rrd(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample") / "s.rrd"
    assert cli_main(["view", str(SAMPLE), "-o", str(out)]) == 0
    return out


def test_view_of_the_1hz_sample_shows_one_stroboscopic_point_per_completed_period(sample_rrd):
    from dea_twin.viz.bagview import read_bag
    data = read_bag(SAMPLE)
    assert data.topics["applied_input"]  # the drive as the integrator applied it
    u_in = data.input_u_V
    changes = data.input_t_s[1:][np.diff(u_in) != 0]
    start, end = changes[0], changes[-1]
    whole = int(np.floor((end - start) + 0.05))  # completed 1 s periods of the drive
    assert whole >= 2
    ts, sets = positions(sample_rrd, "/dea_demo/poincare/points")
    # a point at the end of each completed period (and at the drive's start if a state is there)
    got = [t / 1e9 - start for t in ts]
    assert [round(x) for x in got][-whole:] == list(range(1, whole + 1))
    assert max(abs(x - round(x)) for x in got) < 0.01
    assert [len(s) for s in sets] == list(range(1, len(ts) + 1))
    pts = np.array(sets[-1])
    assert np.isfinite(pts).all() and (np.abs(pts[:, 0] - 3.05) < 0.05).all()
    ts_u, _ = positions(sample_rrd, "/dea_demo/series/voltage", "Scalars:scalars")
    assert len(ts_u) == data.t_s.size


def transforms(path, entity):
    """(times_ns or None for static, scale (n, 2), translation (n, 2)) of an entity's Transform3D."""
    ts, sc, tr = [], [], []
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        if "Transform3D:scale" not in rb.schema.names:
            continue
        times = (rb.column("sim_time").cast("int64").to_pylist() if "sim_time" in rb.schema.names
                 else [None] * rb.num_rows)
        for t, s, x in zip(times, rb.column("Transform3D:scale").to_pylist(),
                           rb.column("Transform3D:translation").to_pylist()):
            ts.append(-1 if t is None else t)
            sc.append(s[0][:2])
            tr.append(x[0][:2])
    o = np.argsort(ts, kind="stable")
    return np.array(ts)[o], np.array(sc)[o], np.array(tr)[o]


def test_the_2d_views_have_axes_labels_and_transforms_that_keep_the_data_in_view(sample_rrd):
    for view, data_entity, comp in (("phase", "trail", "LineStrips2D:strips"),
                                    ("hysteresis", "previous", "LineStrips2D:strips"),
                                    ("poincare", "points", "Points2D:positions")):
        root = f"/dea_demo/{view}"
        ts, sc, tr = transforms(sample_rrd, f"{root}/{data_entity}")
        at, asc, _ = transforms(sample_rrd, f"{root}/axes")
        assert ts.size >= 1 and np.array_equal(ts, at) and np.array_equal(sc, asc), view
        assert (sc[:, 1] < 0).all() and (sc[:, 0] > 0).all()  # y up
        if view != "phase":  # one box for the whole recording, logged once as static data
            assert ts.tolist() == [-1]
        labels = static(sample_rrd, f"{root}/axes/labels", "Points2D:labels")
        if labels is None:  # logged with the box, on the timeline
            _, rows = positions(sample_rrd, f"{root}/axes/labels", "Points2D:labels")
            labels = rows
        assert any("[" in x for x in labels[0]), view  # the axis titles, with units
        times, rows = positions(sample_rrd, f"{root}/{data_entity}", comp)
        assert len(rows) > 0
        for t, row in zip(times, rows):
            k = int(np.searchsorted(ts, t, side="right")) - 1  # the transform in force at t
            assert k >= 0, (view, t)
            pts = np.array([p for item in row for p in (item if comp.startswith("Line") else [item])],
                           dtype=float)
            disp = pts * sc[k] + tr[k]
            eps = 1e-3  # float32 transforms
            assert (disp[:, 0] >= -eps).all() and (disp[:, 0] <= DISPLAY_W + eps).all(), (view, t)
            assert (disp[:, 1] >= -DISPLAY_H - eps).all() and (disp[:, 1] <= eps).all(), (view, t)


# --- view on cut-short and empty bags --------------------------------------------------------
@pytest.mark.parametrize("cut", [0, 5, 1000, "half", -2000, -10])
def test_view_on_a_cut_short_bag_says_one_line_and_shows_the_readable_part(tmp_path, capsys, cut):
    data = SAMPLE.read_bytes()
    n = len(data) // 2 if cut == "half" else (cut if cut >= 0 else len(data) + cut)
    bag = tmp_path / "cut.mcap"
    bag.write_bytes(data[:n])
    out = tmp_path / "cut.rrd"
    rc = cli_main(["view", str(bag), "-o", str(out)])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert "Traceback" not in err
    if n < 30000:
        assert rc == 2 and len(lines) == 1 and lines[0].startswith("dea-twin view: error: ")
        if n == 0:
            assert "is empty (0 bytes)" in lines[0]
        elif n < 8:
            assert "not an MCAP file" in lines[0]
        else:
            assert "incomplete" in lines[0] and "dea-twin bag recover IN OUT" in lines[0]
        return
    assert rc == 0
    warn = [x for x in lines if x.startswith("dea-twin view: warning: ")]
    assert len(warn) == 1 and f"at byte {n}" in warn[0] and "dea-twin bag recover IN OUT" in warn[0]
    shown = int(warn[0].split("showing the ")[1].split()[0])
    ts, _ = positions(out, "/dea_demo/series/stretch", "Scalars:scalars")
    assert 0 < len(ts) == shown


def test_a_bag_of_another_kind_is_refused_in_one_line(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 92)  # 100 bytes: the magic, then nothing usable
    assert cli_main(["view", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dea-twin view: error: ")


# --- screenshot ------------------------------------------------------------------------------
def test_screenshot_errors_are_one_line(tmp_path, capsys, sample_rrd):
    assert cli_main(["screenshot", str(tmp_path / "none.rrd")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"dea-twin screenshot: error: `FILE` {str(tmp_path / 'none.rrd')!r} does not exist")
    assert cli_main(["screenshot", str(sample_rrd), "--chromium", str(tmp_path / "no-chromium"),
                     "-o", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not an executable program" in err[0]
    assert cli_main(["screenshot", str(sample_rrd), "-o", str(sample_rrd / "s.png")]) == 2
    assert "cannot create the folder" in capsys.readouterr().err   # a file in the folder's place
    assert cli_main(["screenshot", str(SAMPLE)]) == 2
    assert "not an .rrd recording" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli_main(["screenshot", str(sample_rrd), "--size", "big"])
    assert exc.value.code == 2


@pytest.mark.skipif(not os.environ.get("DEA_TWIN_SCREENSHOT_TEST"),
                    reason="renders in headless Chromium (a minute of CPU): set DEA_TWIN_SCREENSHOT_TEST=1")
def test_screenshot_renders_the_views(tmp_path, sample_rrd):
    from PIL import Image

    from dea_twin.viz.screenshot import find_chromium, screenshot
    find_chromium()
    res = screenshot(sample_rrd, tmp_path / "s.png", width=800, height=500, max_wait_s=150)
    img = np.asarray(Image.open(res.path).convert("RGB"))
    assert img.shape == (500, 800, 3) and res.stable
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # drawn views, not a blank page


def test_live_sink_fed_the_1hz_sample_shows_stroboscopic_points_and_a_one_period_trail(tmp_path):
    from dea_twin.viz.bagview import read_bag
    from dea_twin.viz.sink import RerunSink
    d = read_bag(SAMPLE)
    out = tmp_path / "live.rrd"
    with RerunSink(save_path=out, root="/dea_demo", rate_hz=200.0) as sink:  # no period given
        assert sink.wait_ready(10.0)
        for a in range(0, d.t_s.size, 20):  # blocks of 20 states, as the node's sink gets them
            sink.feed_samples(d.t_s[a:a + 20], d.u_V[a:a + 20], d.y[a:a + 20], None,
                              d.stresses[a:a + 20])
    assert sink.problems == [] and sink.logged == d.t_s.size
    assert abs(sink.views.period_s - 1.0) < 0.01
    assert sink.views.trail_window_s == 2.0  # max(2 s, one period): a 10 s period would give 10 s
    assert ViewState(PeriodEstimate(10.0), trail_follows_period=True).trail_window_s == 10.0
    ts, sets = positions(out, "/dea_demo/poincare/points")
    # online: this recording's first states are at 0 V (the driver's first command arrived
    # 12 ms after the twin's first state), so the running mid level is 2000 V from the start;
    # the downward crossings at 0.5 and 1.5 s and the upward ones at 1 and 2 s agree, the
    # period is confirmed with the start at 2 s, and the start at 1 s is reported again as
    # periodic (late): two points. The drive stops at 3 s on its mid level, before another
    # upward crossing.
    assert d.u_V[0] == 0.0 and d.u_V[:20].max() > 2000.0
    assert [round(t / 1e9) for t in ts] == [1, 2] and np.isfinite(np.array(sets[-1])).all()
    _, trails = positions(out, "/dea_demo/phase/trail", "LineStrips2D:strips")
    assert all(len(row[0]) >= 2 for row in trails[-3:])
