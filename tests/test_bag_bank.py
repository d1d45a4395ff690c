"""A recorded bank: metadata, 4-column applied rows, replay per actuator, bag info (no ROS).

The synthetic bank is stepped by :class:`BankIntegrator` (the node's kernel) and
replay re-runs each actuator as a single :class:`FixedStepDP5` twin, so a pass is
also the bank ≡ single-twin invariant, in replay.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dea_twin.bag import contract as C
from dea_twin.bag import cdr
from dea_twin.bag.reader import format_info, info_dict, scan
from dea_twin.bag.replay import ReplayError, load_run, members, replay
from dea_twin.config import resolve_bank
from support.synth import write_synthetic_bank

BANK = """base = "vhb4910"
[actuators.left]
mu_alpha_Pa = 16000.0
[actuators.mid]
[actuators.right]
tau_beta_s = [0.5, 5.0, 50.0]
[actuators.soft]
mu_alpha_Pa = 12000.0
eta_alpha_Ns_m = 2.0
"""


@pytest.fixture(scope="module")
def bank_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("bankbag") / "bank.toml"
    f.write_text(BANK)
    return f


ALL = ("left", "mid", "right", "soft")


def _bank(bank_file, names):
    """The resolved sets of `names` (the file's actuators, in any order)."""
    by_name = dict(zip(ALL, resolve_bank(None, bank_file, ALL).actuators))
    return [by_name[n] for n in names]


def _write(path, bank_file, names, **kw):
    kw.setdefault("commands", [(100, 0, 2000.0), (100, 2, 3000.0), (300, 1, 1500.0),
                               (700, 3, 2500.0), (900, 0, 500.0)])
    kw.setdefault("resets", [(1200, 1), (1500, None)])
    return write_synthetic_bank(path, _bank(bank_file, names), names, n_steps=2000,
                                base=resolve_bank(None, bank_file, ALL).base, **kw)


def test_a_bank_replays_bit_for_bit_per_actuator(tmp_path, bank_file):
    names = ("left", "mid", "right", "soft")
    run = _write(tmp_path / "b.mcap", bank_file, names)
    rep = replay(run.path)
    assert rep["passed"] and rep["bitwise_equal"], rep
    assert rep["n_actuators"] == 4 and list(rep["actuators"]) == list(names)
    assert all(a["bitwise_equal"] and a["messages_compared"] == len(run.state_steps)
               for a in rep["actuators"].values())
    # each actuator read back: its own parameters, its own rows, its own columns
    loaded = load_run(run.path)
    assert loaded.meta.actuators == names
    for i, (name, r) in enumerate(members(loaded)):
        assert name == names[i] and r.meta.params == run.params[i]
        assert [(a.step, a.voltage_V, a.event) for a in r.applied] == \
            sorted((a.step, a.voltage_V, a.event) for a in run.applied if a.actuator == i)
        want = np.array([s[i] for s in run.states])
        assert (r.state_y.view(np.uint64) == want.view(np.uint64)).all()


def test_a_bank_behind_amplifiers_replays_bit_for_bit(tmp_path):
    """Amplifier limits on some actuators: replay re-runs each as the single twin behind the
    same limits and meets every state message bit for bit (stresses at the membrane voltage)."""
    f = tmp_path / "amp.toml"
    f.write_text('base = "vhb4910"\n[actuators.cur]\namplifier_current_A = 2e-4\n'
                 '[actuators.free]\n[actuators.slew]\namplifier_slew_V_s = 4e5\n'
                 'amplifier_current_A = 5e-4\n')
    names = ("cur", "free", "slew")
    rb = resolve_bank(None, f, names)
    run = write_synthetic_bank(tmp_path / "amp.mcap", list(rb.actuators), names, n_steps=2000,
                               base=rb.base,
                               commands=[(100, 0, 3000.0), (100, 2, 3000.0), (300, 1, 1500.0),
                                         (700, 0, 500.0), (900, 2, 0.0)],
                               resets=[(1200, 0)])
    assert [p.amplifier_limited for p in run.params] == [True, False, True]
    rep = replay(run.path)
    assert rep["passed"] and rep["bitwise_equal"], rep
    assert all(a["bitwise_equal"] and a["messages_compared"] == len(run.state_steps)
               for a in rep["actuators"].values())


def test_the_order_of_the_actuators_does_not_change_any_trajectory(tmp_path, bank_file):
    a = _write(tmp_path / "a.mcap", bank_file, ("left", "right", "soft"),
               commands=[(100, 0, 2000.0), (100, 1, 3000.0), (400, 2, 1000.0)], resets=())
    b = _write(tmp_path / "b.mcap", bank_file, ("soft", "left", "right"),
               commands=[(100, 1, 2000.0), (100, 2, 3000.0), (400, 0, 1000.0)], resets=())
    ya = {n: r.state_y for n, r in members(load_run(a.path))}
    yb = {n: r.state_y for n, r in members(load_run(b.path))}
    for n in ya:
        assert (ya[n].view(np.uint64) == yb[n].view(np.uint64)).all(), n


def test_against_the_reference_names_the_worst_actuator(tmp_path, bank_file):
    run = _write(tmp_path / "b.mcap", bank_file, ("left", "soft"),
                 commands=[(100, 0, 2000.0), (100, 1, 3500.0)], resets=())
    rep = replay(run.path, against="reference", tolerance=1e-6)
    assert rep["passed"], rep
    per = rep["actuators"]
    worst = max(per, key=lambda n: per[n]["max_abs_error"])
    assert rep["worst_actuator"] == worst
    assert rep["max_abs_error"] == per[worst]["max_abs_error"] < 1e-8
    r = subprocess.run([sys.executable, "-m", "dea_twin", "replay", run.path, "--against",
                        "reference"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and f"worst actuator: {worst}" in r.stdout, r.stdout + r.stderr


def test_a_damaged_actuator_is_the_one_reported(tmp_path, bank_file):
    names = ("left", "mid", "right")
    run = _write(tmp_path / "b.mcap", bank_file, names, resets=(),
                 commands=[(100, 0, 2000.0), (300, 1, 3000.0), (500, 2, 1000.0)])
    # the same run with one value of `mid` changed by one ulp in one state message
    res = scan(run.path, keep_topics=("/state",))
    raw = res.messages["/state"]
    from dea_twin.bag.recorder import Recorder
    rec = Recorder(tmp_path / "bad.mcap", command_topic=None)
    meta = res.metadata_record(C.METADATA_NAME)
    rec.add_metadata(C.METADATA_NAME, meta)
    loaded = load_run(run.path)
    rec._epoch_ns, rec._dt_ns = loaded.meta.epoch_ns, loaded.meta.dt_ns
    rows = [(a.step, a.actuator, a.voltage_V, a.event) for a in loaded.applied]
    rec.record_applied_rows(rows)
    for j, (log_ns, _, data) in enumerate(raw):
        js = cdr.decode_joint_state(data)
        pos = list(js.position)
        if j == 40:
            pos[4] = np.nextafter(pos[4], 10.0)
        rec.record_state(cdr.encode_joint_state(js.stamp_ns, js.name, pos, js.velocity,
                                                js.effort), log_ns)
    rec.close()
    rep = replay(tmp_path / "bad.mcap")
    assert not rep["passed"] and rep["failed_actuators"] == ["mid"]
    assert rep["worst_actuator"] == "mid" and rep["mismatched_messages"] == 1
    assert rep["first_mismatch"]["step"] == run.state_steps[40]
    r = subprocess.run([sys.executable, "-m", "dea_twin", "replay", str(tmp_path / "bad.mcap")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "mid: MISMATCH in 1 messages" in r.stdout, r.stdout + r.stderr


def test_bag_info_shows_the_bank(tmp_path, bank_file):
    names = ("left", "mid", "right", "soft")
    run = _write(tmp_path / "b.mcap", bank_file, names, resets=())
    d = info_dict(scan(run.path))
    assert d["run"]["actuators"] == list(names)
    assert [m["name"] for m in d["run"]["bank"]] == list(names)
    text = format_info(d)
    assert "actuators          4: left, mid, right, soft" in text
    assert "actuator left: mu_alpha_Pa = 16000.0" in text
    assert "actuator mid: the base set" in text
    assert "actuator soft: eta_alpha_Ns_m = 2.0, mu_alpha_Pa = 12000.0" in text
    json.dumps(d)   # --json prints it


def test_bank_metadata_and_rows_are_checked(tmp_path, bank_file):
    names = ("left", "mid")
    rps = _bank(bank_file, names)
    rec = C.run_metadata_record(rps[0], dt_s=1e-4, epoch_ns=0, start_wall_ns=0,
                                actuators=list(zip(names, rps)))
    meta = C.parse_run_metadata(rec)
    assert meta.actuators == names and meta.bank[0].params == rps[0].params
    bad = dict(rec, actuators=json.dumps(["left", "other"]))
    with pytest.raises(ValueError, match="disagree"):
        C.parse_run_metadata(bad)
    members_ = json.loads(rec["bank"])
    members_[1]["params_packed"][0] = float(1.5).hex()
    with pytest.raises(ValueError, match="actuator `mid`"):
        C.parse_run_metadata(dict(rec, bank=json.dumps(members_)))
    rows = C.decode_applied(C.encode_bank_applied_rows([(5, 1, 2000.0, 1), (9, 0, 0.0, 3)]))
    assert rows == [C.AppliedRecord(5, 2000.0, 1, 1), C.AppliedRecord(9, 0.0, 3, 0)]
    with pytest.raises(cdr.CdrError):
        C.decode_applied(C.encode_bank_applied_rows([(5, -1, 2000.0, 1)]))
    # a row for an actuator the bank does not have is refused by replay with the index
    run = _write(tmp_path / "b.mcap", bank_file, names, commands=[(100, 5, 1000.0)], resets=())
    with pytest.raises(ReplayError, match=r"actuator indices \[5\]"):
        load_run(run.path)
