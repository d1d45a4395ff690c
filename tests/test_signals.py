"""Waveform specs: parsing, values, edges and errors."""
import math

import numpy as np
import pytest

from dea_twin.signals import WaveformError, parse_waveform


def test_sine_values():
    w = parse_waveform("sine:offset=2000,amplitude=2000,freq=0.1")
    assert w.kind == "sine" and w.period_s == pytest.approx(10.0)
    t = np.array([0.0, 2.5, 5.0, 7.5])
    np.testing.assert_allclose(w(t), 2000 + 2000 * np.sin(2 * np.pi * 0.1 * t), atol=1e-9)
    assert w.bounds() == (0.0, 4000.0)
    w2 = parse_waveform("sine:amplitude=1,freq=1,phase=1.5707963267948966")
    assert w2(0.0) == pytest.approx(1.0)


def test_step_square_triangle():
    s = parse_waveform("step:level=3000,at=0.5")
    assert s(0.49) == 0.0 and s(0.5) == 3000.0 and s(2.0) == 3000.0
    assert s.breakpoints(0, 1) == [0.5]
    q = parse_waveform("square:offset=2000,amplitude=2000,freq=2,duty=0.25")
    assert [q(t) for t in (0.0, 0.1, 0.125, 0.3, 0.5)] == [4000.0, 4000.0, 0.0, 0.0, 4000.0]
    assert q.breakpoints(0.0, 1.0) == pytest.approx([0.125, 0.5, 0.625])
    tri = parse_waveform("triangle:offset=0,amplitude=1,freq=1")
    np.testing.assert_allclose(tri(np.array([0, 0.125, 0.25, 0.5, 0.75, 1.0])),
                               [0, 0.5, 1, 0, -1, 0], atol=1e-12)
    assert tri.breakpoints(0, 1) == pytest.approx([0.25, 0.75])


def test_chirp_frequency_rises_linearly():
    c = parse_waveform("chirp:amplitude=1,f0=1,f1=11,t1=10")
    # phase 2π(f0 t + (f1-f0) t²/(2 t1))
    t = 3.3
    assert c(t) == pytest.approx(math.sin(2 * math.pi * (t + 0.5 * t * t)))


def test_constant():
    assert parse_waveform("constant:value=1234")(7.0) == 1234.0


def test_csv_piecewise_linear(tmp_path):
    f = tmp_path / "drive.csv"
    f.write_text("t,U\n0,0\n1,1000\n1,3000\n2,3000\n")
    w = parse_waveform(f"csv:path={f}")
    assert w(-1.0) == 0.0
    assert w(0.5) == pytest.approx(500.0)
    assert w(1.0) == 3000.0  # right-continuous at the jump
    assert w(0.999999) == pytest.approx(999.999, rel=1e-6)
    assert w(5.0) == 3000.0
    assert w.breakpoints(0, 3) == [1.0, 2.0]
    assert w.bounds() == (0.0, 3000.0)


@pytest.mark.parametrize("spec,match", [
    ("", "non-empty"),
    ("saw:freq=1", "unknown waveform kind 'saw'"),
    ("sine:amplitude=1,freq=1,frequency=2", "unknown key `frequency` for sine"),
    ("sine:amplitude=1", "sine waveform needs `freq`"),
    ("sine:amplitude=abc,freq=1", "`amplitude` of sine waveform must be a number"),
    ("sine:amplitude=nan,freq=1", "must be finite"),
    ("sine:amplitude=1,freq=0", "`freq` of sine waveform must be positive"),
    ("square:amplitude=1,freq=1,duty=1.5", "`duty` of square waveform must lie in"),
    ("chirp:amplitude=1,f0=1,f1=2,t1=0", "`t1` of chirp waveform must be positive"),
    ("step:level", "expected key=value"),
    ("step:level=1,level=2", "given twice"),
    ("csv:path=/nonexistent/drive.csv", "cannot read `path`"),
])
def test_bad_specs(spec, match):
    with pytest.raises(WaveformError, match=match):
        parse_waveform(spec)


def test_bad_csv_content(tmp_path):
    f = tmp_path / "d.csv"
    f.write_text("t,U\n0,0\n2,1\n1,2\n")
    with pytest.raises(WaveformError, match="times must not decrease"):
        parse_waveform(f"csv:path={f}")
    f.write_text("t,U\n0,0\n1,x\n")
    with pytest.raises(WaveformError, match="must be numbers"):
        parse_waveform(f"csv:path={f}")
    f.write_text("t,U\n")
    with pytest.raises(WaveformError, match="no `t,U` rows"):
        parse_waveform(f"csv:path={f}")


def test_spec_round_trip():
    w = parse_waveform("square:amplitude=5,freq=3")
    assert parse_waveform(w.spec).values == w.values
