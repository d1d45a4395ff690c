"""Self-sensing: the observer fed a measured capacitance C(λ) = εL²λ⁴/H instead of (or beside) λ.

The plant is the one of tests/test_observer.py's tracking test (η_α × 1.3, μ_α drops to 80 % at
t = 3 s, 0.5 Hz sine), measured at 1 kHz by its capacitance with 0.1 % noise (of C at rest).
Fixed seeds: every figure is reproducible; the thresholds leave margin around the measured
values quoted in msgs_doc/observer.md.
"""
import math

import numpy as np
import pytest

from dea_twin import electrical
from dea_twin.config import resolve
from dea_twin.model import pack
from dea_twin.observer.filter import (Observer, ObserverConfig, ObserverError,
                                      capacitance_jacobian)
from dea_twin.observer.plant import simulate_plant, sine_commands

RP = resolve("vhb4910")
NOM = RP.params
DT = RP.recommended_dt_s
EPOCH = 1_700_000_000_000_000_000
REL = 1e-3                      # capacitance noise, relative to C at rest
SIGMA = 1e-3                    # stretch noise
DRIFT_S = 3.0


def test_capacitance_jacobian_is_the_derivative_of_electrical_capacitance():
    P = pack(NOM)
    for lam in (1.5, 3.0, 3.4, 6.0):
        h = 1e-6 * lam
        fd = (electrical.capacitance(lam + h, P) - electrical.capacitance(lam - h, P)) / (2 * h)
        assert capacitance_jacobian(lam, P) == pytest.approx(fd, rel=1e-8)
    # C = εL²λ⁴/H from the physical parameters (MODEL.md, "Electrical side")
    lam = 3.2
    C = NOM.permittivity_F_m * NOM.side_length_m ** 2 * lam ** 4 / NOM.thickness_m
    assert electrical.capacitance(lam, P) == pytest.approx(C, rel=1e-14)
    assert capacitance_jacobian(lam, P) == pytest.approx(4 * C / lam, rel=1e-14)


def test_capacitance_noise_is_relative_to_rest_and_validated():
    obs = Observer(NOM, DT, config=ObserverConfig(capacitance_noise_rel=2e-3))
    c0 = electrical.capacitance(NOM.lambda0, pack(NOM))
    assert obs.capacitance_noise_F == pytest.approx(2e-3 * c0, rel=1e-15)
    with pytest.raises(ObserverError, match="capacitance_noise_rel"):
        ObserverConfig(capacitance_noise_rel=0.0)
    with pytest.raises(ObserverError, match="kind"):
        obs.process(1000, 3.0e-10, kind="voltage")
    up = obs.process(1000, math.nan, kind="capacitance")
    assert up.status == "nan" and up.kind == "capacitance"


@pytest.fixture(scope="module")
def drift_run():
    n = int(8.0 / DT)
    cmds = sine_commands(n, DT, every=100)
    run = simulate_plant(NOM.replace(eta_alpha_Ns_m=1.3), DT, n, cmds, measure_every=10,
                         noise_std=SIGMA, seed=7, drift=((int(DRIFT_S / DT), {"mu_alpha_scale": 0.8}),),
                         epoch_ns=EPOCH)
    P = pack(NOM)
    c0 = electrical.capacitance(NOM.lambda0, P)
    rng = np.random.default_rng(11)
    cap = electrical.capacitance(run.truth[:, 0], P) + REL * c0 * rng.standard_normal(len(run.truth))
    return run, cap


def _run(run, cap, *, stretch, capacitance):
    cfg = ObserverConfig(measurement_noise=SIGMA, capacitance_noise_rel=REL,
                         estimate_params=("mu_alpha_scale",))
    obs = Observer(NOM, DT, epoch_ns=run.epoch_ns, config=cfg)
    for k, u in run.commands:
        obs.add_input(k, u)
    xs, sd, ups = [], [], []
    for i in range(len(run.values)):
        stamp = int(run.stamps_ns[i])
        if stretch:
            ups.append(obs.process(stamp, float(run.values[i])))
        if capacitance:
            ups.append(obs.process(stamp, float(cap[i]), kind="capacitance"))
        cp = obs._hist.head
        xs.append(cp.x.copy())
        sd.append(np.sqrt(np.diag(cp.C)))
    return obs, ups, np.array(xs), np.array(sd)


def _figures(run, xs, sd):
    t = run.steps * DT
    settled = ((t > 1.0) & (t < DRIFT_S)) | (t > DRIFT_S + 1.0)
    lam_in = np.abs(xs[:, 0] - run.truth[:, 0]) <= 2 * sd[:, 0]
    after = t > DRIFT_S + 1.0
    mu_in = np.abs(xs[:, 5] - 0.8) <= 2 * sd[:, 5]
    pre = (t > 2.0) & (t < DRIFT_S)
    return dict(lam_2sigma=lam_in[settled].mean(), mu_2sigma=mu_in[after].mean(),
                mu_end=xs[-1, 5], mu_end_std=sd[-1, 5], lam_rms=float(np.sqrt(np.mean(
                    (xs[settled, 0] - run.truth[settled, 0]) ** 2))), lam_std=sd[settled, 0].mean(),
                before=(np.abs(xs[pre, 5] - 1.0) <= 2 * sd[pre, 5]).mean(),
                before_max=float(np.abs(xs[pre, 5] - 1.0).max()), before_sd=float(sd[pre, 5].mean()))


@pytest.fixture(scope="module")
def by_capacitance(drift_run):
    run, cap = drift_run
    return _run(run, cap, stretch=False, capacitance=True)


@pytest.fixture(scope="module")
def by_stretch(drift_run):
    run, cap = drift_run
    return _run(run, cap, stretch=True, capacitance=False)


def test_capacitance_alone_tracks_stretch_and_mu_alpha_drift(drift_run, by_capacitance):
    run, _ = drift_run
    obs, ups, xs, sd = by_capacitance
    f = _figures(run, xs, sd)
    print("capacitance only:", f)
    assert all(u.kind == "capacitance" for u in ups)
    assert f["lam_2sigma"] >= 0.9          # λ inside its 2σ band (honest bound, not luck)
    assert f["before"] >= 0.9              # scale at 1 (within 2σ) before the drift
    assert f["mu_2sigma"] >= 0.9           # tracked within 1 s of the drift
    assert abs(f["mu_end"] - 0.8) <= 2 * f["mu_end_std"] and f["mu_end_std"] < 0.01
    # the innovations are in F, whitened: mean NIS over the settled part near 1
    t = run.steps * DT
    nis = np.array([u.nis for u in ups])[(t > DRIFT_S + 1.0)]
    assert 0.8 < nis.mean() < 1.25
    # refused only at the drift, before the scale moves (measured: 38 gated, 2 recoveries)
    assert obs.counts["gated"] + obs.counts["recovered"] <= 60
    assert obs.counts["reinitialized"] == 0 and obs.counts["accepted"] >= len(ups) - 60


def test_capacitance_and_stretch_together(drift_run, by_capacitance, by_stretch):
    """Both sensors at each stamp (two scalar updates). λ is tighter than with either alone,
    and the scale tracks the drift as with either sensor alone.

    At the drift the gate refuses the measurements of 19 stamps in a row (38 readings) and
    the first of the 20th re-inflates the covariance (one recovery): the gate's run counts
    stamps, so two sensors do not halve its length. Measured: 0.7984 ± 0.0029 at t = 8 s.
    """
    run, cap = drift_run
    obs, ups, xs, sd = _run(run, cap, stretch=True, capacitance=True)
    f = _figures(run, xs, sd)
    f_c = _figures(run, by_capacitance[2], by_capacitance[3])
    f_s = _figures(run, by_stretch[2], by_stretch[3])
    print("both:", f, "\nstretch only:", f_s)
    assert [u.kind for u in ups[:4]] == ["stretch", "capacitance"] * 2
    assert f["lam_2sigma"] >= 0.9
    assert f["mu_2sigma"] >= 0.9           # tracked within 1 s of the drift
    assert abs(f["mu_end"] - 0.8) <= 2 * f["mu_end_std"] and f["mu_end_std"] < 0.01
    assert obs.counts["reinitialized"] == 0
    # the recovery comes after 19 gated stamps, each with both readings gated
    recovered = [i for i, u in enumerate(ups) if u.status == "recovered"]
    assert len(recovered) == 1
    run_before = ups[recovered[0] - 38:recovered[0]]
    assert [u.status for u in run_before] == ["gated"] * 38
    assert len({u.stamp_ns for u in run_before}) == 19
    # two independent sensors: λ tighter than with either alone, and more accurate
    assert f["lam_std"] < min(f_c["lam_std"], f_s["lam_std"])
    assert f["lam_rms"] < min(f_c["lam_rms"], f_s["lam_rms"])


def test_gate_run_counts_stamps_not_readings():
    """Two wild readings per stamp: the covariance is re-inflated at the 20th gated stamp (the
    first reading of it), not at the 20th reading; one reading per stamp recovers at the 20th."""
    cfg = ObserverConfig(measurement_noise=SIGMA)
    P = pack(NOM)
    for per_stamp in (1, 2):
        obs = Observer(NOM, DT, epoch_ns=EPOCH, config=cfg)
        obs.add_input(0, 0.0)
        statuses = []
        for j in range(1, 21):
            stamp = EPOCH + j * 1_000_000
            lam = 3.5 + 1e-5 * j           # no two alike: not a stuck sensor
            statuses.append(obs.process(stamp, lam).status)
            if per_stamp == 2:
                statuses.append(obs.process(stamp, float(electrical.capacitance(lam, P)),
                                            kind="capacitance").status)
        # with two, the second reading of the recovering stamp meets the re-inflated filter
        want = ["gated"] * (19 * per_stamp) + ["recovered"] + ["accepted"] * (per_stamp - 1)
        assert statuses == want, per_stamp
        # a rewind to before the run replays it to the same statuses (the run is in the checkpoints)
        late = obs.process(EPOCH + 500_000, 3.0)
        assert late.status == "accepted" and late.reapplied == len(want)
        assert obs.counts["recovered"] == 1 and obs.counts["gated"] == 19 * per_stamp


def test_stretch_path_unchanged_by_the_capacitance_setting(drift_run):
    """The capacitance noise setting changes nothing for a stretch-only stream, bit for bit."""
    run, cap = drift_run
    outs = []
    for rel in (1e-3, 5e-2):
        obs = Observer(NOM, DT, epoch_ns=run.epoch_ns,
                       config=ObserverConfig(measurement_noise=SIGMA, capacitance_noise_rel=rel))
        for k, u in run.commands[:50]:
            obs.add_input(k, u)
        for i in range(500):
            obs.process(int(run.stamps_ns[i]), float(run.values[i]))
        outs.append(obs.estimate().C.tobytes() + obs.estimate().x.tobytes())
    assert outs[0] == outs[1]


@pytest.mark.parametrize("stretch", [False, True])
def test_offline_estimate_of_a_capacitance_bag_is_the_live_computation(tmp_path, capsys, stretch):
    """`dea-twin estimate` on a bag whose `measurement` carries `capacitance` (with or without
    `stretch`): the rows of the same Observer calls, bit for bit, and the kind in the CSV."""
    from dea_twin.cli import main
    from dea_twin.observer.offline import estimate_bag
    from dea_twin.observer.plant import write_plant_bag
    n = int(1.0 / DT)
    cmds = sine_commands(n, DT, every=100)
    run = simulate_plant(NOM.replace(eta_alpha_Ns_m=1.3), DT, n, cmds, measure_every=10,
                         noise_std=SIGMA, seed=5, epoch_ns=EPOCH)
    P = pack(NOM)
    cap = electrical.capacitance(run.truth[:, 0], P) * (
        1 + REL * np.random.default_rng(4).standard_normal(len(run.truth)))
    cfg = ObserverConfig(measurement_noise=SIGMA, capacitance_noise_rel=REL,
                         estimate_params=("mu_alpha_scale",))
    bag = tmp_path / "run.mcap"
    st = write_plant_bag(bag, RP, run, observer=cfg.as_dict(), capacitance_F=cap, stretch=stretch)
    assert st.level == 0
    live = Observer(NOM, DT, epoch_ns=EPOCH, config=cfg)
    live.add_input(0, 0.0)
    for k, u in cmds:
        live.add_input(k, u)
    rows = []
    for i in range(len(run.values)):
        if stretch:
            rows.append(live.process(int(run.stamps_ns[i]), float(run.values[i])))
        rows.append(live.process(int(run.stamps_ns[i]), float(cap[i]), kind="capacitance"))
    data, res = estimate_bag(bag)
    assert len(res.updates) == len(rows)
    assert all(vars(a) == vars(b) for a, b in zip(res.updates, rows))
    assert np.array_equal(res.estimates[-1].C, live.estimate().C)
    out = tmp_path / "est"
    assert main(["estimate", str(bag), "--out", str(out)]) == 0
    capsys.readouterr()
    lines = (out / "innovation.csv").read_text().splitlines()
    assert lines[0].endswith(",kind") and len(lines) == len(rows) + 1
    kinds = [ln.rsplit(",", 1)[1] for ln in lines[1:]]
    assert kinds.count("capacitance") == len(run.values)
    assert kinds.count("stretch") == (len(run.values) if stretch else 0)
    assert (out / "estimate.png").stat().st_size > 0
