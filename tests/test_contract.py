"""The output contract (`dea_twin.runtime.layout`): one table of channels, held to every writer.

A channel added to the table (here a dummy one, monkeypatched in) must show up in a bag,
in `simulate`'s CSV, in the demo's states.csv writer and in the Rerun view of the bag,
with no other code change.
"""
from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from support.engine_bag import engine_bag

from dea_twin.config import resolve
from dea_twin.model import pack
from dea_twin.runtime import layout as L


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def _random_rows(n: int, seed: int = 7):
    rng = np.random.default_rng(seed)
    Y = np.column_stack([rng.uniform(2.0, 5.0, n), rng.normal(0, 3, n),
                         rng.uniform(2.0, 5.0, (n, 3))])
    F = rng.normal(0, 5, (n, 5))
    F[::7, 3] = np.nan                       # an unknown derivative now and then
    U = rng.uniform(0, 6000, n)
    return Y, F, U


# --- the table ------------------------------------------------------------------------------
def test_names_are_unique_and_the_state_rows_cover_every_joint_and_array():
    names = [c.name for c in L.CHANNELS]
    assert len(set(names)) == len(names)
    cells = [(c.joint, c.field) for c in L.state_channels()]
    assert len(set(cells)) == len(cells) == 3 * len(L.JOINT_NAMES)
    assert L.JOINT_NAMES == ("stretch", "xi_1", "xi_2", "xi_3")
    assert sorted(c.state_index for c in L.CHANNELS if c.state_index is not None) == [0, 1, 2, 3, 4]


def test_simulate_header_is_kept_exactly():
    from dea_twin.simulate import csv_header
    # the state columns as always, then the electrical outputs (issue 24: the rig)
    elec = ("capacitance", "charge", "current", "power", "energy", "field", "breakdown_margin")
    assert ",".join(csv_header()) == "t,U,lambda,dlambda,xi1,xi2,xi3," + ",".join(elec)
    assert L.states_csv_header() == (
        "stamp_ns", "step", "t", "U", "lambda", "dlambda", "xi1", "xi2", "xi3", "dxi1", "dxi2",
        "dxi3", "stress_elec", "stress_b1", "stress_b2", "stress_b3", *elec)


def test_the_state_message_is_the_table_bit_for_bit():
    """`state_arrays` (the single twin's scalar path) and `bank_state_arrays` equal the
    table's formulas on the same random states, bit for bit."""
    p = resolve("vhb4910").params
    P = pack(p)
    Y, F, U = _random_rows(64)
    table = L.output_values(L.STATE_TOPIC_ROLE, Y, U, P, F)
    bank = L.bank_state_arrays(Y, F, U, np.repeat(P.reshape(-1, 1), len(U), axis=1))
    for i in range(len(U)):
        arrays = dict(zip(("position", "velocity", "effort"), L.state_arrays(Y[i], F[i], U[i], p)))
        for j, c in enumerate(L.state_channels()):
            want = arrays[c.field][L.JOINT_NAMES.index(c.joint)]
            assert _bits(table[i, j]) == _bits(want), (c.name, i)
        for got, want in zip(bank, arrays.values()):
            assert (_bits(got[i]) == _bits(want)).all()


def test_y_from_arrays_inverts_state_arrays():
    p = resolve("vhb4910").params
    Y, F, U = _random_rows(16)
    pos, vel, _ = L.bank_state_arrays(Y, F, U, np.repeat(pack(p).reshape(-1, 1), 16, axis=1))
    assert (_bits(L.y_from_arrays(pos, vel)) == _bits(Y)).all()


def test_held_voltages_last_row_of_a_step_holds_and_zero_before_the_first():
    steps = [5, 2, 5, 9]
    volts = [100.0, 50.0, 200.0, 0.0]
    got = L.held_voltages(steps, volts, np.arange(12))
    assert got.tolist() == [0, 0, 50, 50, 50, 200, 200, 200, 200, 0, 0, 0]
    assert L.held_voltages([], [], [0, 3], u0=7.0).tolist() == [7.0, 7.0]


# --- exact times in CSVs ----------------------------------------------------------------------
@pytest.mark.parametrize("step,dt_ns,text", [(0, 100_000, "0.0"), (150, 100_000, "0.015"),
                                              (20_000, 100_000, "2.0"), (3, 10_000, "0.00003"),
                                              (12_345_678_901, 100_000, "1234567.8901")])
def test_step_time_text_is_the_exact_decimal(step, dt_ns, text):
    assert L.step_time_text(step, dt_ns) == text
    assert L.step_time_text_s(step, dt_ns * 1e-9) == text
    assert float(text) == float(step * dt_ns) / 1e9 or abs(float(text) - step * dt_ns * 1e-9) \
        <= 2e-16 * abs(float(text))


def test_simulate_csv_times_carry_no_float_noise():
    from dea_twin.signals import parse_waveform
    from dea_twin.simulate import simulate, write_csv
    p = resolve("vhb4910").params
    tr = simulate(p, parse_waveform("step:level=3000"), 0.03, 1e-4, 0.005)
    buf = io.StringIO()
    write_csv(tr, buf, p)
    rows = list(csv.reader(buf.getvalue().splitlines()))
    assert [r[0] for r in rows[1:]] == ["0.0", "0.005", "0.01", "0.015", "0.02", "0.025", "0.03"]
    # the other columns are the trajectory's floats, bit for bit
    vals = np.array([[float(x) for x in r[1:]] for r in rows[1:]])
    assert (_bits(vals[:, 1:6]) == _bits(tr.y)).all() and (_bits(vals[:, 0]) == _bits(tr.u_V)).all()
    # then the electrical outputs, those of dea_twin.electrical (the current over the step
    # before each row)
    names = [n for n, _, _ in __import__("dea_twin.electrical").electrical.CHANNELS]
    for j, name in enumerate(names):
        assert (_bits(vals[:, 6 + j]) == _bits(getattr(tr.electrical, name))).all(), name


# --- a new channel is one row -----------------------------------------------------------------
def _dummy(Y, F, U, PT):
    return 2.0 * U + Y[:, 0]


@pytest.fixture
def dummy_channel(monkeypatch):
    row = L.Channel("dummy", "V", "a test output: 2U + λ", "dummy_out", "dummy", "position", _dummy,
                    color=(10, 200, 10))
    monkeypatch.setattr(L, "CHANNELS", L.CHANNELS + (row,))
    return row


def test_a_dummy_channel_reaches_simulate_csv(dummy_channel):
    from dea_twin.signals import parse_waveform
    from dea_twin.simulate import csv_header, simulate, write_csv
    p = resolve("vhb4910").params
    assert csv_header()[-1] == "dummy"
    tr = simulate(p, parse_waveform("step:level=3000"), 0.01, 1e-4, 0.005)
    buf = io.StringIO()
    write_csv(tr, buf, p)
    rows = list(csv.DictReader(buf.getvalue().splitlines()))
    assert [float(r["dummy"]) for r in rows] == (2.0 * tr.u_V + tr.y[:, 0]).tolist()
    with pytest.raises(ValueError, match="`params` is needed"):
        write_csv(tr, io.StringIO())


def test_a_dummy_channel_reaches_states_csv(dummy_channel, tmp_path):
    out = tmp_path / "states.csv"
    arrays = np.arange(2 * 12, dtype=float).reshape(2, 12)
    L.write_states_csv(out, [10, 20], [1, 2], 100_000, [0.0, 5.0], arrays,
                       {"dummy_out": np.array([[1.5], [2.5]])})
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert [r["dummy"] for r in rows] == ["1.5", "2.5"]
    assert [r["t"] for r in rows] == ["0.0001", "0.0002"]
    assert [r["dlambda"] for r in rows] == ["4.0", "16.0"]    # stretch velocity: column 4


def test_a_dummy_channel_reaches_a_bag_and_its_rerun_view(dummy_channel, tmp_path):
    from dea_twin.bag.cdr import decode_joint_state
    from dea_twin.bag.reader import scan
    from dea_twin.bag.replay import load_run, replay
    from dea_twin.viz.bagview import bag_to_rrd, read_bag
    bag = tmp_path / "run.mcap"
    engine_bag(bag)
    res = scan(bag, keep_topics=("/dea/dummy_out",))
    msgs = [decode_joint_state(m[2]) for m in res.messages["/dea/dummy_out"]]
    assert msgs and all(m.name == ("dummy",) for m in msgs)
    run = load_run(bag)
    y = {int(k): row for k, row in zip(run.state_steps, run.state_y)}
    ks = np.array([m.stamp_ns // 100_000 for m in msgs])
    rows = ([r.step for r in run.applied], [r.voltage_V for r in run.applied])
    u, u_before = L.held_voltages(*rows, ks), L.held_voltages(*rows, ks - 1)
    assert any(v > 0 for v in u)
    for m, k, uk, ub in zip(msgs, ks, u, u_before):   # the formula of the row, bit for bit
        # (in lockstep the state at a command's step may go out before the command is taken)
        assert _bits(m.position[0]) in (_bits(2.0 * uk + y[k][0]), _bits(2.0 * ub + y[k][0]))
    rep = replay(bag)                                 # state and output replay bit for bit
    assert rep["passed"] and rep["bitwise_equal"], rep
    assert rep["outputs"]["dummy_out"]["bitwise_equal"]
    assert rep["outputs"]["dummy_out"]["messages_compared"] == len(msgs)
    data = read_bag(bag)
    assert data.topics["dummy_out"] == "/dea/dummy_out"
    n_out = sum(len(t) for t in L.output_topics().values())     # the electrical ones too
    assert data.outputs.shape == (data.t_s.size, n_out) and np.isfinite(data.outputs[1:]).all()
    rrd = tmp_path / "run.rrd"
    bag_to_rrd(bag, rrd)
    from rerun.chunk import RrdReader
    entities = {ch.entity_path for ch in RrdReader(str(rrd)).stream().to_chunks()}
    assert "/dea/series/dummy" in entities, sorted(entities)
    # a formula that is not the one recorded fails the replay, naming the topic
    row = L.Channel("dummy", "V", "another formula", "dummy_out", "dummy", "position",
                    lambda Y, F, U, PT: 2.0 * U + Y[:, 0] + 1e-9)
    L.CHANNELS = L.CHANNELS[:-1] + (row,)
    rep = replay(bag)
    assert not rep["passed"] and rep["bitwise_equal"]          # the state itself still agrees
    out = rep["outputs"]["dummy_out"]
    assert not out["bitwise_equal"] and out["mismatched_channels"] == ["dummy"]
    assert out["max_ulps"] > 2 and out["mismatched_messages"] == len(msgs)
    from dea_twin.bag.commands import _fmt_report
    assert (f"MISMATCH on dummy_out: {len(msgs)} of {len(msgs)} messages differ, in dummy"
            in _fmt_report(rep)), _fmt_report(rep)
    assert not any("breakdown margin" in n for n in rep["notes"])


def test_msgs_doc_holds_the_channel_table():
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "msgs_doc" / "node.md").read_text()
    start = text.index("<!-- channel table")
    body = text[text.index("\n", start) + 1:text.index("<!-- end channel table -->")].strip()
    assert body == L.channel_table(), "regenerate with dea_twin.runtime.layout.channel_table()"


def test_a_dummy_channel_reaches_the_live_rerun_view(dummy_channel, tmp_path):
    from rerun.chunk import RrdReader
    from dea_twin.runtime.sinks import Sample
    from dea_twin.viz.node_sink import RerunNodeSink
    rrd = tmp_path / "live.rrd"
    sink = RerunNodeSink(save_path=str(rrd))
    y = (3.0, 0.0, 3.0, 3.0, 3.0)
    # the output-topic values in table order: every other output channel, then the dummy
    n_other = sum(len(c) for t, c in L.output_topics().items() if t != "dummy_out")
    for k in range(5):
        sink.on_sample(Sample(k, k * 1e-3, 2000.0, y, (0.0,) * 5, (0.0,) * 4, k * 10 ** 6, 0,
                              (1.0,) * n_other + (4003.0 + k,)))
    sink.close()
    entities = {ch.entity_path for ch in RrdReader(str(rrd)).stream().to_chunks()}
    assert any(e.endswith("/series/dummy") for e in entities), sorted(entities)
