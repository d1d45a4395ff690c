"""`dea-twin view` of a bank bag (no ROS): the selected actuator's views under /<name>, its own
columns and applied rows bit for bit, the summary of all stretches under /bank, the errors of
--actuator, and single-twin bags as before."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from dea_twin.bag import cdr
from dea_twin.bag.cdr import decode_joint_states_bulk, joint_state_padding
from dea_twin.bag.reader import scan
from dea_twin.cli import main as cli_main
from dea_twin.config import resolve_bank
from dea_twin.viz.bagview import (BagError, bag_to_rrd,
                                  read_bag, read_bank)
from dea_twin.viz.bank import MAX_SUMMARY_SERIES, summary_selection
from support.synth import write_synthetic_bank

SAMPLE = Path(__file__).resolve().parent.parent / "bags" / "paper_sine_1hz.mcap"
BIN = Path(sys.executable).parent
NAMES = ("left", "mid", "right")
BANK = """base = "vhb4910"
[actuators.left]
mu_alpha_Pa = 16000.0
[actuators.mid]
[actuators.right]
tau_beta_s = [0.5, 5.0, 50.0]
"""


def _commands(n: int, n_steps: int, every: int = 50):
    """A travelling staircase wave: actuator i gets its own voltages, phase-shifted."""
    out = []
    for k in range(every, n_steps, every):
        for i in range(n):
            out.append((k, i, 2000.0 + 1500.0 * np.sin(2 * np.pi * (k / 1000.0 - i / n))))
    return out


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    d = tmp_path_factory.mktemp("viewbank")
    f = d / "bank.toml"
    f.write_text(BANK)
    b = resolve_bank(None, f, NAMES)
    return write_synthetic_bank(d / "bank.mcap", list(b.actuators), NAMES, n_steps=3000,
                                commands=_commands(3, 3000), base=b.base)


def _entities(path) -> set[str]:
    return {c.entity_path for c in RrdReader(str(path)).stream().to_chunks()}


def _scalars(path, entity) -> tuple[np.ndarray, np.ndarray]:
    ts, vs = [], []
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        if "Scalars:scalars" in rb.schema.names and "sim_time" in rb.schema.names:
            ts += rb.column("sim_time").cast("int64").to_pylist()
            vs += [v[0] for v in rb.column("Scalars:scalars").to_pylist()]
    o = np.argsort(ts, kind="stable")
    return np.array(ts)[o], np.array(vs, dtype=float)[o]


def _recorded_columns(path):
    """position, velocity, effort (m, 4N) of the state messages, decoded one by one."""
    msgs = scan(path, keep_topics=("/state",)).messages["/state"]
    js = [cdr.decode_joint_state(m[2]) for m in msgs]
    return (np.array([j.position for j in js]), np.array([j.velocity for j in js]),
            np.array([j.effort for j in js]), list(js[0].name))


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@pytest.mark.parametrize("name", NAMES)
def test_the_selected_actuator_is_its_recorded_columns_and_its_own_rows(bank, name):
    d = read_bag(bank.path, actuator=name)
    i = NAMES.index(name)
    assert d.actuator == name and d.actuators == NAMES
    pos, vel, eff, joints = _recorded_columns(bank.path)
    cols = [joints.index(f"{name}/{j}") for j in ("stretch", "xi_1", "xi_2", "xi_3")]
    assert cols == list(range(4 * i, 4 * i + 4))
    want_y = np.column_stack([pos[:, cols[0]], vel[:, cols[0]], pos[:, cols[1:]]])
    assert (_bits(d.y) == _bits(want_y)).all()
    assert (_bits(d.stresses) == _bits(eff[:, cols])).all()
    # the synthetic run's own states of this actuator, bit for bit
    assert (_bits(d.y) == _bits(np.array([s[i] for s in bank.states]))).all()
    # U at each state: the last applied row of this actuator with step <= k
    rows = sorted((a.step, j, a.voltage_V) for j, a in enumerate(bank.applied) if a.actuator == i)
    want_u = [next(v for s, _, v in reversed(rows) if s <= k) for k in bank.state_steps]
    assert (_bits(d.u_V) == _bits(want_u)).all()
    assert d.topics["applied_input"] and d.input_u_V.size == len(rows)
    # all stretches, for the summary
    assert (_bits(d.bank_stretch) == _bits(pos[:, 0::4])).all()


def test_the_default_actuator_is_the_first(bank):
    assert read_bag(bank.path).actuator == "left"


def test_the_rrd_has_the_actuator_under_its_name_and_the_summary_of_all(bank, tmp_path):
    out, info = bag_to_rrd(bank.path, tmp_path / "b.rrd", actuator="right")
    ents = _entities(out)
    for e in ("/right/series/voltage", "/right/series/stretch", "/right/series/stretch_rate",
              "/right/series/xi/1", "/right/stress/electrostatic", "/right/phase/trail",
              "/right/phase/state", "/right/hysteresis/current", "/right/hysteresis/state",
              "/right/phase/axes", "/right/hysteresis/axes"):
        assert e in ents, e
    assert not any(e.startswith(("/left", "/mid", "/dea/", "/dea_")) for e in ents), sorted(ents)
    summary = sorted(e for e in ents if e.startswith("/bank/stretch/"))
    assert summary == [f"/bank/stretch/{n}" for n in sorted(NAMES)]
    assert not any(e.startswith("/bank/stretch_range") for e in ents)
    assert info["summary"] == {"actuators": 3, "series": 3, "envelope": False}
    d = read_bag(bank.path, actuator="right")
    for i, n in enumerate(NAMES):
        t, v = _scalars(out, f"/bank/stretch/{n}")
        assert (_bits(v) == _bits(d.bank_stretch[:, i])).all()
        assert (t == np.round(d.t_s * 1e9).astype(np.int64)).all()
    _, lam = _scalars(out, "/right/series/stretch")
    assert (_bits(lam) == _bits(d.y[:, 0])).all()
    _, u = _scalars(out, "/right/series/voltage")
    assert (_bits(u) == _bits(d.u_V)).all()


def test_a_large_bank_draws_at_most_32_stretches_and_their_envelope(tmp_path):
    names = [f"a{i}" for i in range(40)]
    b = resolve_bank(None, None, names)
    run = write_synthetic_bank(tmp_path / "big.mcap", list(b.actuators), names, n_steps=400,
                               commands=_commands(40, 400, every=100))
    out, info = bag_to_rrd(run.path, tmp_path / "big.rrd", actuator="a17")
    assert info["summary"]["series"] <= MAX_SUMMARY_SERIES and info["summary"]["envelope"]
    ents = _entities(out)
    drawn = {e.rsplit("/", 1)[-1] for e in ents if e.startswith("/bank/stretch/")}
    assert len(drawn) == info["summary"]["series"] and {"a0", "a17", "a39"} <= drawn
    d = read_bag(run.path, actuator="a17")
    for key, fn in (("min", np.min), ("max", np.max)):
        _, v = _scalars(out, f"/bank/stretch_range/{key}")
        assert (_bits(v) == _bits(fn(d.bank_stretch, axis=1))).all()


def test_summary_selection():
    assert summary_selection(8, 3).tolist() == list(range(8))
    s = summary_selection(1000, 517)
    assert s.size <= MAX_SUMMARY_SERIES and 517 in s and s[0] == 0 and s[-1] == 999
    assert (np.diff(s) > 0).all()


def test_view_errors_for_a_bad_actuator(bank, tmp_path, capsys):
    # as a user runs it: exit 2, one line, no traceback
    r = subprocess.run([str(BIN / "dea-twin"), "view", bank.path, "--actuator", "lef", "--save",
                        str(tmp_path / "x.rrd")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dea-twin view: error: `--actuator` 'lef'")
    assert "did you mean 'left'?" in lines[0] and "left, mid, right" in lines[0]
    assert cli_main(["view", str(SAMPLE), "--actuator", "left", "--save", str(tmp_path / "y.rrd")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dea-twin view: error: `--actuator` 'left'")
    assert "single twin" in lines[0] and "leave --actuator out" in lines[0]
    assert not (tmp_path / "x.rrd").exists() and not (tmp_path / "y.rrd").exists()
    with pytest.raises(BagError, match="not a bank"):
        read_bag(SAMPLE, actuator="left")


def test_view_of_a_bank_names_the_actuator_it_shows(bank, tmp_path, capsys):
    assert cli_main(["view", bank.path, "--save", str(tmp_path / "a.rrd")]) == 0
    err = capsys.readouterr().err
    assert "a bank of 3 actuators (left, mid, right); showing the first, 'left'" in err
    assert "under /left/" in err and "under /bank/stretch/" in err
    assert cli_main(["view", bank.path, "--actuator", "mid", "--root", "/rig", "--save",
                     str(tmp_path / "b.rrd")]) == 0
    assert "showing the first" not in capsys.readouterr().err
    ents = _entities(tmp_path / "b.rrd")
    assert "/rig/mid/phase/trail" in ents and "/rig/bank/stretch/right" in ents


def test_all_actuators_from_one_scan(bank, tmp_path, capsys):
    every = read_bank(bank.path, actuator="mid")
    assert [d.actuator for d in every] == list(NAMES)
    for d in every:
        one = read_bag(bank.path, actuator=d.actuator)
        for a, b in ((d.y, one.y), (d.u_V, one.u_V), (d.stresses, one.stresses),
                     (d.input_u_V, one.input_u_V), (d.cmd_u_V, one.cmd_u_V)):
            assert (_bits(a) == _bits(b)).all()
    assert cli_main(["view", bank.path, "--actuator", "mid", "--all-actuators", "--save",
                     str(tmp_path / "all.rrd")]) == 0
    assert "all 3 actuators under /NAME/ (one tab each, 'mid' open)" in capsys.readouterr().err
    ents = _entities(tmp_path / "all.rrd")
    for n in NAMES:
        assert {f"/{n}/phase/trail", f"/{n}/hysteresis/previous", f"/bank/stretch/{n}"} <= ents
    assert cli_main(["view", str(SAMPLE), "--all-actuators", "--save", str(tmp_path / "s.rrd")]) == 2
    assert "holds a single twin" in capsys.readouterr().err
    assert len(read_bank(SAMPLE)) == 1


def test_a_single_twin_bag_is_shown_as_before(tmp_path):
    d = read_bag(SAMPLE)
    assert d.actuator is None and d.actuators == () and d.bank_stretch is None
    out, info = bag_to_rrd(SAMPLE, tmp_path / "s.rrd")
    ents = _entities(out)
    assert "summary" not in info and not any(e.startswith("/bank") for e in ents)
    assert "/dea_demo/phase/trail" in ents and "/dea_demo/series/stretch" in ents


def test_bulk_decoding_ignores_uninitialised_padding(bank):
    """rmw leaves CDR padding as it finds it; the node's messages carry arbitrary bytes there."""
    raw = [bytes(m[2]) for m in scan(bank.path, keep_topics=("/state",)).messages["/state"]]
    pads = joint_state_padding(raw[0])
    assert pads, "a JointState with an empty frame_id has padding after it"
    rng = np.random.default_rng(1)
    dirty = []
    for data in raw:
        b = bytearray(data)
        for p in pads:
            b[p] = int(rng.integers(1, 256))
        dirty.append(bytes(b))
    clean, noisy = decode_joint_states_bulk(raw), decode_joint_states_bulk(dirty)
    assert clean is not None and noisy is not None
    for a, b in zip(clean[2:], noisy[2:]):
        assert (_bits(a) == _bits(b)).all()
    assert (clean[0] == noisy[0]).all()


def _origins(container) -> list[str]:
    out = []
    for c in container.contents:
        out += _origins(c) if hasattr(c, "contents") and not hasattr(c, "origin") else [str(c.origin)]
    return out


def test_the_blueprint_has_the_summary_above_the_actuators_views(bank):
    from dea_twin.viz.bank import view_layout
    d = read_bag(bank.path, actuator="mid")
    paths, summary, bp = view_layout(d)
    assert paths.root == "/mid" and summary == "/bank"
    top = bp.root_container
    assert str(top.contents[0].origin) == "/bank" and "all 3 actuators" in str(top.contents[0].name)
    below = _origins(top.contents[1])
    assert "/mid/phase" in below and "/mid/hysteresis" in below and "/mid/poincare" in below
    assert all(o.startswith("/mid/") for o in below)
    _, _, bp = view_layout(d, "/rig", all_actuators=True)
    tabs = bp.root_container.contents[1]
    assert [str(t.name) for t in tabs.contents] == list(NAMES) and tabs.active_tab == 1
    assert "/rig/right/phase" in _origins(tabs)
    assert not any("/electrical/" in o for o in _origins(top))   # not recorded: no views of it
    from dea_twin.viz.bank import bank_blueprint
    from dea_twin.viz.blueprint import EntityPaths
    bp = bank_blueprint(paths, summary, n_actuators=3, n_shown=3, outputs=("electrical",),
                        tabs=[EntityPaths(f"/{a}") for a in NAMES])
    for a in NAMES:
        assert f"/{a}/electrical/capacitance" in _origins(bp.root_container.contents[1])
