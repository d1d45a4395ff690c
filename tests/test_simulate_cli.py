"""`dea-twin simulate` and `dea-twin params` as a user runs them."""
import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from dea_twin.cli import main
from dea_twin.reference import reference_waveform
from dea_twin.signals import parse_waveform


def _run(*args):
    return subprocess.run([sys.executable, "-m", "dea_twin", *args], capture_output=True, text=True)


def test_simulate_csv_format(tmp_path, vhb):
    out = tmp_path / "sim.csv"
    r = _run("simulate", "--duration", "0.5", "--sample-period", "0.01", "--out", str(out))
    assert r.returncode == 0, r.stderr
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["t", "U", "lambda", "dlambda", "xi1", "xi2", "xi3", "capacitance",
                       "charge", "current", "power", "energy", "field", "breakdown_margin"]
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (51, 14)
    np.testing.assert_allclose(data[:, 0], np.arange(51) * 0.01, rtol=0, atol=1e-12)
    assert data[0, :7].tolist() == [0.0, 2000.0, 3.0, 0.0, 3.0, 3.0, 3.0]
    c0 = 4.11e-11 * 0.01 ** 2 * 81 / 0.001
    assert data[0, 7:].tolist() == pytest.approx([c0, c0 * 2000, 0.0, 0.0, 0.5 * c0 * 2000 ** 2,
                                                  2000 * 9 / 0.001, 2000 * 9 / 0.001 / (
                                                      51e6 * (1 / 9) ** -0.25 * 3 ** 0.63)],
                                                 rel=1e-13)
    w = parse_waveform("sine:offset=2000,amplitude=2000,freq=0.1")
    np.testing.assert_allclose(data[:, 1], w(data[:, 0]), rtol=1e-12)
    ref = reference_waveform(vhb.params, w, data[:, 0])
    assert np.abs(data[:, 2] - ref[:, 0]).max() < 1e-8
    assert "simulated 0.5 s" in r.stderr and "rows ->" in r.stderr


def test_simulate_to_stdout_and_reference_solver(capsys):
    assert main(["simulate", "--duration", "0.02", "--sample-period", "0.01",
                 "--waveform", "step:level=3000", "--solver", "reference"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("t,U,lambda,dlambda,xi1,xi2,xi3,capacitance,") and len(out) == 4


def test_simulate_seed_preset_uses_its_dt(tmp_path):
    out = tmp_path / "s.csv"
    r = _run("simulate", "--preset", "seed-paper-trends", "--duration", "0.01",
             "--sample-period", "0.005", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "dt=1e-05 s" in r.stderr


@pytest.mark.parametrize("args,match", [
    (["--dt", "3e-4"], "beyond the explicit Dormand–Prince stability bound"),
    (["--sample-period", "0.00015"], "whole multiple of dt"),
    (["--waveform", "sine:freq=1"], "sine waveform needs `amplitude`"),
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--params", "/nonexistent.toml"], "cannot read parameter file"),
    (["--duration", "-1"], "`duration` must be non-negative"),
])
def test_simulate_bad_input_is_a_clear_error(args, match):
    r = _run("simulate", "--duration", "0.01", *args) if "--duration" not in args else \
        _run("simulate", *args)
    assert r.returncode == 2
    assert match in r.stderr and "Traceback" not in r.stderr


def test_simulate_lock_is_exit_3(tmp_path):
    f = tmp_path / "p.toml"
    # no breakdown (35 kV breaks vhb4910 down at once, see test_simulate_breakdown_is_exit_3)
    f.write_text('base = "vhb4910"\n[params]\nbreakdown_field_V_m = 1e12\n')
    # 35 kV at a dt just inside the guard: even the refined sub-steps jump the lock
    r = _run("simulate", "--params", str(f), "--waveform", "constant:value=35000",
             "--duration", "0.0099", "--dt", "3e-5", "--sample-period", "3e-4",
             "--out", str(tmp_path / "x.csv"))
    assert r.returncode == 3, r.stderr
    assert "Gent lock" in r.stderr


def test_simulate_breakdown_is_exit_3(tmp_path):
    """A 1 kV/s ramp on vhb4910 breaks down near 9.73 s (tests/test_electrical.py has the
    independent figure): exit status 3, the failure named, the rows up to it written."""
    out = tmp_path / "ramp.csv"
    r = _run("simulate", "--waveform", "triangle:amplitude=10000,freq=0.025", "--duration", "10",
             "--sample-period", "0.01", "--out", str(out))
    assert r.returncode == 3, r.stderr
    assert "dielectric breakdown" in r.stderr and "Traceback" not in r.stderr
    assert "at t = 9.72" in r.stderr
    rows = list(csv.DictReader(out.open()))
    assert 0.99 < float(rows[-1]["breakdown_margin"]) < 1.0
    assert float(rows[-1]["t"]) == pytest.approx(9.72)


def test_params_command_prints_derived(capsys):
    assert main(["params", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["preset"] == "vhb4910"
    assert info["derived"]["sigma_Pa"] == pytest.approx(53724.455, rel=1e-6)
    assert info["derived"]["eta_beta_Ns_m"] == pytest.approx([21.105, 232.05, 884.45], rel=1e-4)
    assert 2.12e-4 < info["stability"]["dt_max_s"] < 2.14e-4
    assert main(["params", "--preset", "seed-paper-trends"]) == 0
    text = capsys.readouterr().out
    assert "sigma_Pa" in text and "tau_beta_s" in text and "0.03037" in text


def test_params_flags_an_unstable_recommended_dt_and_simulate_follows_the_bound(tmp_path):
    f = tmp_path / "stiff.toml"
    f.write_text('base = "vhb4910"\n[params]\neta_alpha_Ns_m = 3\n')
    r = _run("params", "--params", str(f))
    assert r.returncode == 0, r.stderr
    assert "WARNING: the recommended dt 0.0001 s is beyond the stability bound" in r.stdout
    js = json.loads(_run("params", "--params", str(f), "--json").stdout)["stability"]
    assert js["recommended_dt_stable"] is False
    assert js["default_dt_s"] < js["dt_max_s"] < 1e-4
    out = tmp_path / "s.csv"
    r = _run("simulate", "--params", str(f), "--duration", "0.2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"using dt = {js['default_dt_s']:g} s" in r.stderr
    assert f"of dt={js['default_dt_s']:g} s" in r.stderr
    # the shipped preset is unchanged: no note
    r = _run("params")
    assert "WARNING" not in r.stdout


@pytest.mark.parametrize("u_max,text", [
    ("1e7", "the stability bound 1.397e-10 s of these parameters over 0–1e+07 V is below the "
            "finest step the twin takes (1e-09 s: stamps are whole nanoseconds); lower `--u-max`"),
    ("1e300", "no equilibrium at U = 1.25e+299 V for these parameters: the stretch runs into "
              "the Gent lock λ = 7.336, where no explicit step is stable; lower `--u-max`"),
])
def test_params_refuses_a_u_max_without_a_step_in_one_line(u_max, text):
    # these ran for minutes (1e7) or forever (1e300): the root continuation took 50 V steps
    for extra in ([], ["--json"]):
        r = _run("params", "--u-max", u_max, *extra)
        assert r.returncode == 2 and r.stdout == ""
        assert r.stderr == f"dea-twin params: error: {text}\n"


def test_default_dt_rounds_below_the_bound(vhb):
    from dea_twin.integrate import default_dt, stability_bound
    c = default_dt(vhb.params, 1e-4, 4000.0)
    assert c.dt_s == 1e-4 and c.note is None
    stiff = vhb.params.replace(eta_alpha_Ns_m=3.0)
    c = default_dt(stiff, 1e-4, 4000.0)
    b = stability_bound(stiff, 4000.0).dt_max_s
    assert c.dt_s <= 0.9 * b and c.dt_s > 0.3 * b and c.note
    assert round(c.dt_s * 1e9) == c.dt_s * 1e9   # a whole number of nanoseconds


def test_simulate_warns_when_the_waveform_goes_negative(tmp_path):
    r = _run("simulate", "--waveform", "triangle:amplitude=1000,freq=1", "--duration", "0.1",
             "--out", str(tmp_path / "t.csv"))
    assert r.returncode == 0, r.stderr
    assert "warning: the waveform goes down to -1000 V" in r.stderr
    r = _run("simulate", "--duration", "0.1", "--out", str(tmp_path / "u.csv"))
    assert "warning" not in r.stderr


@pytest.mark.parametrize("args,text", [
    (["simulate", "--dt", "1e-300", "--duration", "0.01"], "at most 1e+10 steps per run"),
    (["simulate", "--duration", "1e300"], "at most 1e+10 steps per run"),
    (["map", "--workers", "-1"], "must be a positive integer"),
    (["view", "bags/paper_sine_1hz.mcap", "--period", "1e-300", "-o", "x.rrd"], "give the drive's period"),
])
def test_absurd_sizes_are_one_line_errors(args, text, tmp_path):
    import os
    import shutil
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    shutil.copytree(os.path.join(root, "bags"), tmp_path / "bags")
    r = subprocess.run([sys.executable, "-m", "dea_twin", *args, *(["--out", str(tmp_path / "o")]
                        if args[0] in ("simulate", "map") else [])],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and text in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_fifo_is_not_a_bag_path(tmp_path):
    import os
    from dea_twin.bag.writer import BagWriteError, McapBagFile
    fifo = tmp_path / "x.mcap"
    os.mkfifo(fifo)
    with pytest.raises(BagWriteError, match="FIFO or a socket, not a file"):
        McapBagFile(fifo)
