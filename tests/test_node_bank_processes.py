"""Bank nodes in processes of their own: the bank demo, `drive --actuators` arguments, and two
bank nodes side by side driven with a travelling wave, one recording and replayed bit for bit.

Apart from test_node_bank.py so that its module-scoped bank node does not run beside these
(three real-time twins on a two-core machine left the drives seconds behind).
"""
from __future__ import annotations

import pytest
from support.domains import free_domain
from support.twin_graph import BANK_3 as BANK, BankClient, node_env, twin_graph

pytestmark = pytest.mark.ros


def test_bank_demo_and_drive_arguments(tmp_path):
    import json
    import os
    import subprocess
    import sys
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = tmp_path / "bank"
    r = subprocess.run([sys.executable, "-m", "dea_twin", "demo", "--actuators", "3", "--duration",
                        "2.2", "--waveform", "sine:offset=2000,amplitude=2000,freq=1", "--out",
                        str(out)], env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["actuators"] == ["a0", "a1", "a2"] and s["phase_step_deg"] == 120.0
    assert all(s["analysis"].get(n, {}).get("periods", 0) >= 1 for n in s["actuators"]), \
        (s["analysis"], s["real_time"], r.stdout[-3000:])
    header = (out / "states.csv").read_text().splitlines()[0].split(",")
    assert header[3:] == [f"a{i}/{c}" for i in range(3) for c in ("U", "lambda")]
    # the demo records the bank: each actuator replays bit for bit; the views are written
    from dea_twin.bag.replay import replay
    rep = replay(out / "run.mcap")
    assert rep["passed"] and rep["n_actuators"] == 3 and rep["bitwise_equal"], rep
    assert (out / "run.rrd").stat().st_size > 0 and s["outputs"]["rerun"] == "run.rrd"
    assert s["outputs"]["bag"] == "run.mcap" and s["outputs"]["states"] == "states.csv"
    assert "dea-twin replay" in r.stdout and "--actuator a2" in r.stdout, r.stdout
    # a travelling wave needs a periodic waveform; one waveform per actuator must match N
    for args, text in ((["demo", "--actuators", "2", "--waveform", "step:level=1000"],
                        "needs a periodic waveform"),
                       (["drive", "--actuators", "a,b,c", "--waveform", "constant:value=1",
                         "--waveform", "constant:value=2"], "one per actuator, got 2"),
                       (["drive", "--waveform", "constant:value=1", "--phase-step", "10"],
                        "needs `--actuators")):
        r = subprocess.run([sys.executable, "-m", "dea_twin", *args], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and text in r.stderr and "Traceback" not in r.stderr, r.stderr


BANK8 = """base = "vhb4910"
[actuators.a1]
mu_alpha_Pa = 16000.0
[actuators.a2]
tau_beta_s = [0.5, 5.0, 50.0]
[actuators.a3]
eta_alpha_Ns_m = 2.0
[actuators.a4]
mu_alpha_Pa = 20000.0
mu_beta_Pa = [24000.0, 25000.0, 11000.0]
[actuators.a6]
tau_beta_s = [0.8, 8.0, 80.0]
[actuators.a7]
mu_alpha_Pa = 14000.0
"""
NAMES8 = tuple(f"a{i}" for i in range(8))


def test_two_bank_nodes_side_by_side_a_travelling_wave_recorded_and_replayed(tmp_path):
    """Two bank nodes in their own namespaces, each driven by `dea-twin drive --actuators`;
    the one recording (8 heterogeneous actuators) replays bit for bit per actuator."""
    import json
    import signal
    import subprocess
    import sys

    from dea_twin.bag.replay import load_run, members, replay
    f8 = tmp_path / "bank8.toml"
    f8.write_text(BANK8)
    f3 = tmp_path / "bank3.toml"
    f3.write_text(BANK)
    bag = tmp_path / "bank8.mcap"
    wave = "sine:offset=2000,amplitude=1500,freq=2"
    with twin_graph({"/k1": (f"actuators:=[{', '.join(NAMES8)}]", f"params_file:={f8}",
                             f"record_path:={bag}"),
                     "/k2": ("actuators:=[left, mid, right]", f"params_file:={f3}")}) \
            as (procs, clients):
        c1, c2 = BankClient(clients["/k1"].node, "/k1"), BankClient(clients["/k2"].node, "/k2")
        for c in (c1, c2):   # the first configure may compile the bank kernel
            c.wait(lambda c=c: c.states and c.joints, f"states of {c.ns}", timeout=120)
        drives = [subprocess.Popen(
            [sys.executable, "-m", "dea_twin", "drive", "--actuators", ",".join(names),
             "--waveform", wave, "--phase-step", str(step), "--duration", "1.5",
             "--ros-args", "-r", f"__ns:={ns}"], env=node_env(), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
            for ns, names, step in (("/k1", NAMES8, 45), ("/k2", ("left", "mid", "right"), 120))]
        for d in drives:
            out, err = d.communicate(timeout=60)
            assert d.returncode == 0 and "sent" in err, err
        # both nodes applied commands to all their actuators, each its own
        for c, n in ((c1, 8), (c2, 3)):
            c.wait(lambda c=c, n=n: {a[1] for a in c.applied if a[3] == 1} == set(range(n)),
                   f"commands applied to the {n} actuators of {c.ns}")
        assert list(c2.joints[-1].name) == ["left", "mid", "right"]
        assert len(c1.states[-1].position) == 32
        procs["/k1"].send_signal(signal.SIGINT)
        _, err = procs["/k1"].communicate(timeout=30)
        assert procs["/k1"].returncode == 0, err[-2000:]
        assert procs["/k2"].poll() is None
    rep = replay(bag)
    assert rep["passed"] and rep["n_actuators"] == 8, json.dumps(rep)[:2000]
    assert all(a["bitwise_equal"] for a in rep["actuators"].values())
    # a travelling wave: at one step the actuators hold different voltages, 45° apart
    run = load_run(bag)
    per = dict(members(run))
    assert list(per) == list(NAMES8)
    firsts = [next(r.step for r in m.applied if r.event == 1) for m in per.values()]
    assert max(firsts) - min(firsts) < 1000     # driven together
    k = max(r.step for r in per["a0"].applied if r.event == 1)
    held = [[r.voltage_V for r in m.applied if r.step <= k and r.event == 1][-1]
            for m in per.values()]
    assert len(set(held)) == 8, held
    r = subprocess.run([sys.executable, "-m", "dea_twin", "bag", "info", str(bag)],
                       capture_output=True, text=True, timeout=60)
    assert "actuators          8: a0, a1, a2, a3, a4, a5, a6, a7" in r.stdout
    assert "actuator a3: eta_alpha_Ns_m = 2.0" in r.stdout


NAMES40 = tuple(f"s{i:02d}" for i in range(40))


def test_a_bank_of_several_slices_reports_every_actuator_in_one_array_in_order():
    """A bank's diagnostics are built a slice of actuators per tick of a short timer
    (runtime/report.py), the rest of the node's work in between: a bank of 40 takes three
    slices, and each /diagnostics message still holds the engine and all 40 actuators, in
    order, once each, before the statuses that follow them."""
    from dea_twin.runtime.report import SLICE_ACTUATORS
    assert len(NAMES40) > 2 * SLICE_ACTUATORS
    with twin_graph({"/k40": (f"actuators:=[{', '.join(NAMES40)}]",)}) as (procs, clients):
        c = BankClient(clients["/k40"].node, "/k40")
        for _ in range(2):   # the first of a run and one of a later period
            d = c.next_diag(lambda d: "engine" in d and NAMES40[0] in d,
                            "a diagnostics message of the bank of 40")
            parts = list(d)     # then joint_commands (and recorders, estimators: none here)
            assert parts[:41] == ["engine", *NAMES40] and parts[41:] == ["joint_commands"]
            assert d["engine"][2]["lifecycle_state"] == "active"
            assert all(d[n][1] == "running" for n in NAMES40)
