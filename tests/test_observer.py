"""The observer: an EKF on the KV-GM model following a "plant" twin through a noisy sensor.

Statistical checks use fixed seeds, so every figure below is reproducible; the
thresholds leave margin around the measured values quoted in msgs_doc/observer.md.
"""
import math

import numpy as np
import pytest

from dea_twin.config import resolve
from dea_twin.model import jacobian, pack, rhs, P_RATE_B, P_TWO_MU_A
from dea_twin.observer import _kernels as K
from dea_twin.observer import health as H
from dea_twin.observer.filter import Observer, ObserverConfig, ObserverError, scaled_packed
from dea_twin.observer.plant import simulate_plant, sine_commands, write_plant_bag

RP = resolve("vhb4910")
NOM = RP.params
DT = RP.recommended_dt_s
SIGMA = 1e-3
EPOCH = 1_700_000_000_000_000_000


def mismatched_plant():
    """The actuator differs from the twin's nominal parameters."""
    return NOM.replace(eta_alpha_Ns_m=1.3, mu_beta_Pa=[m * 0.97 for m in NOM.mu_beta_Pa],
                       tau_beta_s=[t * 1.05 for t in NOM.tau_beta_s])


def _bits(update):
    """An Update as a tuple with its floats as bit patterns (NaN-safe exact comparison)."""
    return tuple(np.float64(v).view(np.int64).item() if isinstance(v, float) else v
                 for v in vars(update).values())


def run_filter(run, cfg, *, order=None, inputs=None):
    obs = Observer(NOM, DT, epoch_ns=run.epoch_ns, config=cfg)
    for k, u in (run.commands if inputs is None else inputs):
        obs.add_input(k, u)
    idx = range(len(run.values)) if order is None else order
    ups, xs, sd, lv = [], [], [], []
    for i in idx:
        ups.append(obs.process(int(run.stamps_ns[i]), float(run.values[i])))
        cp = obs._hist.head
        xs.append(cp.x.copy())
        sd.append(np.sqrt(np.diag(cp.C)))
        lv.append(obs.mismatch.level)
    return obs, ups, np.array(xs), np.array(sd), np.array(lv)


@pytest.fixture(scope="module")
def converge():
    n = int(10.0 / DT)
    cmds = sine_commands(n, DT, every=100)
    run = simulate_plant(mismatched_plant(), DT, n, cmds, measure_every=10, noise_std=SIGMA,
                         seed=1, y0=[3.0, 0.0, 3.06, 2.96, 3.0], epoch_ns=EPOCH)
    return run, run_filter(run, ObserverConfig(measurement_noise=SIGMA))


@pytest.fixture(scope="module")
def mu_step():
    """Nominal plant whose μ_α drops by 20 % at t = 3 s; 500 Hz measurements for 8 s."""
    n = int(8.0 / DT)
    cmds = sine_commands(n, DT, every=100)
    run = simulate_plant(NOM.replace(eta_alpha_Ns_m=1.3), DT, n, cmds, measure_every=20,
                         noise_std=SIGMA, seed=2, drift=((30000, {"mu_alpha_scale": 0.8}),),
                         epoch_ns=EPOCH)
    return run


# --- kernels ------------------------------------------------------------------------------
def test_jacobian_and_parameter_columns():
    y = np.array([3.1, 0.4, 3.05, 3.0, 2.99])
    P = pack(NOM)
    codes = np.array([0, 1, 2, 3], dtype=np.int64)
    th = np.array([1.1, 0.9, 1.2, 1.05])
    Ps = scaled_packed(P, ("mu_alpha_scale", "eta_beta_scale", "eta_alpha_scale",
                           "electrostatic_scale"), th)
    A = np.zeros((9, 9))
    K.aug_jacobian(y, 2500.0, Ps, codes, th, A)
    ref = jacobian(y, 2500.0, Ps)
    assert np.allclose(A[:5, :5], ref, rtol=1e-12, atol=1e-9 * np.abs(ref).max())
    names = ("mu_alpha_scale", "eta_beta_scale", "eta_alpha_scale", "electrostatic_scale")
    for j in range(4):
        h = 1e-6
        tp, tm = th.copy(), th.copy()
        tp[j] += h
        tm[j] -= h
        fd = (rhs(0, y, 2500.0, scaled_packed(P, names, tp))
              - rhs(0, y, 2500.0, scaled_packed(P, names, tm))) / (2 * h)
        assert np.allclose(A[:5, 5 + j], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max() + 1e-12)
    # the dead load is the nominal one
    assert scaled_packed(P, ("mu_alpha_scale",), [0.8])[9] == P[9]
    assert scaled_packed(P, ("mu_alpha_scale",), [0.8])[P_TWO_MU_A] == P[P_TWO_MU_A] * 0.8
    assert scaled_packed(P, ("eta_beta_scale",), [2.0])[P_RATE_B] == P[P_RATE_B] / 2.0


def test_covariance_step_matches_van_loan_quadrature():
    from scipy.linalg import expm
    y = np.array([3.05, 0.0, 3.0, 3.0, 3.0])
    P = pack(NOM)
    A = np.zeros((7, 7))
    K.aug_jacobian(y, 2000.0, P, np.array([0, 1], dtype=np.int64), np.ones(2), A)
    q = np.array([1e-8, 4.0, 4e-6, 4e-6, 4e-6, 4e-6, 4e-6])
    C0 = np.diag([1e-4, 1.0, 2.5e-3, 2.5e-3, 2.5e-3, 0.09, 0.09])
    for n in (1, 20):
        C = C0.copy()
        K.propagate_cov(A, q, DT, n, C)
        T = n * DT
        Phi = expm(A * T)
        # composite Gauss–Legendre (40 panels × 8 nodes) of expm(As) Q expm(As)^T
        gx, gw = np.polynomial.legendre.leggauss(8)
        edges = np.linspace(0.0, T, 41)
        Qd = np.zeros((7, 7))
        for a, b in zip(edges[:-1], edges[1:]):
            for xg, wg in zip(gx, gw):
                E = expm(A * (0.5 * (a + b) + 0.5 * (b - a) * xg))
                Qd += 0.5 * (b - a) * wg * (E * q) @ E.T
        ref = Phi @ C0 @ Phi.T + Qd
        scale = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))
        assert np.abs((C - ref) / scale).max() < 1e-9
        assert np.array_equal(C, C.T)


def test_joseph_update_keeps_covariance_symmetric_positive():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(7, 7))
    C = M @ M.T + 1e-6 * np.eye(7)
    x = np.zeros(7)
    C2 = C.copy()
    nu, S = K.joseph_update(x, C2, 0.1, 1e-6)
    assert S == C[0, 0] + 1e-6 and nu == 0.1
    ref = C - np.outer(C[:, 0], C[:, 0]) / S
    assert np.allclose(C2, ref, atol=1e-12 * np.abs(C).max())
    assert np.array_equal(C2, C2.T) and K.is_spd(C2)


# --- settings and health --------------------------------------------------------------------
@pytest.mark.parametrize("kw, word", [
    ({"measurement_noise": 0.0}, "measurement_noise"),
    ({"measurement_noise": float("nan")}, "measurement_noise"),
    ({"estimate_params": ("mu_alpha",)}, "estimate_params"),
    ({"history": 0}, "history"),
    ({"warn_alpha": 1.5}, "warn_alpha"),
])
def test_bad_settings_name_the_setting(kw, word):
    with pytest.raises(ObserverError, match=word):
        ObserverConfig(**kw)
    with pytest.raises(ObserverError, match="unknown observer setting `bogus`"):
        ObserverConfig.from_mapping({"bogus": 1})
    cfg = ObserverConfig(estimate_params="mu_alpha_scale, eta_beta_scale")
    assert cfg.estimate_params == ("mu_alpha_scale", "eta_beta_scale")
    assert ObserverConfig.from_mapping(cfg.as_dict()) == cfg


def test_health_functions():
    from scipy.stats import chi2
    lo, hi = H.nis_bounds(200, 1e-3)
    assert hi == pytest.approx(chi2.isf(5e-4, 200) / 200) and lo < 1 < hi
    s = H.MismatchState()
    e1 = H.nis_bounds(10, 1e-6)[1]
    w1 = H.nis_bounds(10, 1e-3)[1]
    s = H.mismatch_step(s, 5.0, 5, 10, 100, warn_alpha=1e-3, error_alpha=1e-6)
    assert s.level == H.OK                       # window not full: no verdict
    s = H.mismatch_step(s, (w1 + e1) / 2, 10, 10, 200, warn_alpha=1e-3, error_alpha=1e-6)
    assert (s.name, s.since_ns, s.error_since_ns) == ("WARN", 200, None)
    s = H.mismatch_step(s, e1 + 1, 10, 10, 300, warn_alpha=1e-3, error_alpha=1e-6)
    assert (s.name, s.since_ns, s.error_since_ns) == ("ERROR", 200, 300)
    s = H.mismatch_step(s, (w1 + e1) / 2, 10, 10, 400, warn_alpha=1e-3, error_alpha=1e-6)
    assert s.name == "ERROR"                     # left only under the WARN bound
    s = H.mismatch_step(s, 1.0, 10, 10, 500, warn_alpha=1e-3, error_alpha=1e-6)
    assert (s.name, s.since_ns) == ("OK", None)
    assert H.measurement_age_s(3_000_000_000, 1_000_000_000) == 2.0
    assert H.measurement_age_s(1, None) == math.inf


# --- convergence and consistency -------------------------------------------------------------
def test_converges_on_a_mismatched_plant(converge):
    run, (obs, ups, xs, sd, lv) = converge
    m = len(xs)
    err = xs[:, :5] - run.truth
    late = slice(m // 2, m)
    # λ within 3σ (its reported σ) on the second half; the figure is 100 % for this seed
    inside = np.abs(err[late, 0]) <= 3 * sd[late, 0]
    assert inside.mean() >= 0.99
    assert np.abs(err[late, 0]).max() < 3 * SIGMA
    # the unmeasured ξ_i converge from their 0.06/0.04 initial errors
    e0 = np.abs(err[:50, 2:4]).max(axis=0)
    e_end = np.sqrt((err[-1000:, 2:5] ** 2).mean(axis=0))
    assert e0[0] > 0.03 and e0[1] > 0.02
    assert e_end[0] < 3e-3 and e_end[1] < 2e-2 and e_end[2] < 4e-2
    # ξ1 (τ 0.6 s) is within its 3σ; ξ2, ξ3 (τ 6.6 s, 61 s) are still converging after 10 s,
    # and on a plant with other parameters their reported σ is optimistic meanwhile
    assert (np.abs(err[late, 2]) <= 3 * sd[late, 2]).mean() >= 0.99
    # NIS of the second half consistent with χ²₁ (mean 1, two-sided 99 % bounds of the mean)
    nis = np.array([u.nis for u in ups[m // 2:]])
    lo, hi = H.nis_bounds(nis.size, 0.01)
    assert lo < nis.mean() < hi, nis.mean()
    assert obs.counts["accepted"] == m and not (lv[m // 2:] > 0).any()


def test_tracks_a_twenty_percent_step_in_mu_alpha(mu_step):
    run = mu_step
    obs, ups, xs, sd, lv = run_filter(run, ObserverConfig(
        measurement_noise=SIGMA, estimate_params=("mu_alpha_scale",)))
    t = run.steps * DT
    before = t < 3.0
    assert np.abs(xs[before & (t > 2.0), 5] - 1.0).max() < 2 * sd[before & (t > 2.0), 5].max()
    after = t > 4.0                    # tracked within 1 s of the step (measured: 0.04 s)
    err = xs[after, 5] - 0.8
    assert (np.abs(err) <= 2 * sd[after, 5]).mean() >= 0.9
    assert abs(xs[-1, 5] - 0.8) <= 2 * sd[-1, 5]
    assert sd[-1, 5] < 0.01
    # with the scale tracked the status is back to OK after the step
    assert lv[-500:].max() == H.OK


def test_mismatch_turns_error_without_tracking(mu_step):
    run = mu_step
    obs, ups, xs, sd, lv = run_filter(run, ObserverConfig(measurement_noise=SIGMA))
    t = run.steps * DT
    assert lv[t < 3.0].max() == H.OK
    i_err = int(np.argmax(lv == H.ERROR))
    assert lv[i_err] == H.ERROR
    delay = t[i_err] - 3.0
    assert 0 <= delay < 0.05          # measured: 0.008 s (4 measurements at 500 Hz)
    assert obs.mismatch.level == H.ERROR
    since = obs.health()["mismatch_since_ns"]
    assert since is not None and (since - EPOCH) * 1e-9 >= 3.0
    assert obs.counts["gated"] > 0


def test_false_alarm_rate_without_mismatch():
    """40 s at 500 Hz on the mismatched (but unchanging) plant: the status stays OK."""
    n = int(40.0 / DT)
    cmds = sine_commands(n, DT, every=100)
    run = simulate_plant(mismatched_plant(), DT, n, cmds, measure_every=20, noise_std=SIGMA,
                         seed=7, epoch_ns=EPOCH)
    obs, ups, xs, sd, lv = run_filter(run, ObserverConfig(measurement_noise=SIGMA))
    warm = run.steps * DT > 2.0
    rate = (lv[warm] > 0).mean()
    assert rate <= 0.005, rate       # measured 4 of 19 000 (0.02 %) for this seed
    nis = np.array([u.nis for u in ups])[warm]
    lo, hi = H.nis_bounds(nis.size, 0.01)
    assert lo < nis.mean() < hi, nis.mean()
    assert obs.counts["gated"] <= 5


# --- bad streams, latency, determinism -------------------------------------------------------
@pytest.fixture(scope="module")
def short_run():
    n = int(3.0 / DT)
    cmds = sine_commands(n, DT, every=100)
    return simulate_plant(NOM, DT, n, cmds, measure_every=10, noise_std=SIGMA, seed=4,
                          epoch_ns=EPOCH)


def test_out_of_order_equals_stamp_order_bit_for_bit(short_run):
    run = short_run
    m = len(run.values)
    rng = np.random.default_rng(11)
    delay = rng.integers(0, 5_000_000, size=m)           # up to 5 ms late
    order = np.argsort(run.stamps_ns + delay, kind="stable")
    assert (np.diff(order) < 0).any()
    cfg = ObserverConfig(measurement_noise=SIGMA)
    o1, u1, x1, *_ = run_filter(run, cfg)
    o2, u2, x2, *_ = run_filter(run, cfg, order=order)
    assert o2.events["reordered"] > 50
    assert np.array_equal(o1._hist.head.x, o2._hist.head.x)
    assert np.array_equal(o1._hist.head.C, o2._hist.head.C)
    # a late measurement's innovation is computed at its own place: once every earlier-stamped
    # measurement has arrived, it is the innovation of stamp order
    by_stamp = {u.stamp_ns: u.nis for u in u1}
    complete = np.maximum.accumulate(order) == np.arange(m)   # all before it have arrived
    late = [u for j, u in enumerate(u2) if u.reapplied > 0 and complete[j]]
    assert len(late) > 50 and all(by_stamp[u.stamp_ns] == u.nis for u in late)


def test_out_of_order_behind_a_limiting_amplifier_equals_stamp_order():
    """The observed twin behind a current-limited amplifier (every command change a ramp of
    several steps): late measurements send the filter back to checkpoints in the middle of
    ramps, and the checkpoints hold the amplifier's last voltage, so the result is stamp
    order's, bit for bit."""
    p = NOM.replace(amplifier_current_A=2e-5)        # about 6 V per step at rest
    n = int(0.6 / DT)
    run = simulate_plant(p, DT, n, sine_commands(n, DT, every=100), measure_every=10,
                         noise_std=SIGMA, seed=4, epoch_ns=EPOCH)
    m = len(run.values)
    delay = np.random.default_rng(12).integers(0, 5_000_000, size=m)
    outs = []
    for order in (np.arange(m), np.argsort(run.stamps_ns + delay, kind="stable")):
        obs = Observer(p, DT, epoch_ns=run.epoch_ns, config=ObserverConfig(measurement_noise=SIGMA))
        for k, u in run.commands:
            obs.add_input(k, u)
        for i in order:
            obs.process(int(run.stamps_ns[i]), float(run.values[i]))
        outs.append(obs)
    assert outs[0]._integ.current_limited_steps > 300       # the ramps are there
    assert outs[1].events["reordered"] > 50
    assert np.array_equal(outs[0]._hist.head.x, outs[1]._hist.head.x)
    assert np.array_equal(outs[0]._hist.head.C, outs[1]._hist.head.C)


def test_bad_streams_are_refused_counted_and_survived(short_run):
    run = short_run
    stamps = [int(s) for s in run.stamps_ns]
    vals = [float(v) for v in run.values]
    stuck = vals[int(round(2.0 / DT)) // 10 - 1]
    feed = []
    for i, (s, z) in enumerate(zip(stamps, vals)):
        t = (s - EPOCH) * 1e-9
        if 1.0 <= t < 1.5:
            continue                                   # a 0.5 s gap
        if i % 97 == 0:
            feed.append((s, math.nan))                 # NaN
            continue
        if 2.0 <= t < 2.1:
            z = stuck                                  # the sensor sticks for 0.1 s
        feed.append((s, z))
        if i == 800:
            feed.append((s, z))                        # a duplicate
        if i == 1700:
            feed.append((s, z + 0.5))                  # a wild value
    # a burst: 40 measurements of 1.6-1.64 s arrive together, newest first
    burst = [j for j, (s, _) in enumerate(feed) if 1.6 <= (s - EPOCH) * 1e-9 < 1.64]
    chunk = [feed[j] for j in burst][::-1]
    feed = [f for j, f in enumerate(feed) if j not in set(burst)]
    at = next(j for j, (s, _) in enumerate(feed) if (s - EPOCH) * 1e-9 >= 1.65)
    feed[at:at] = chunk
    feed.append((stamps[100], vals[100]))              # 2.9 s late: older than the history
    obs = Observer(NOM, DT, epoch_ns=EPOCH, config=ObserverConfig(measurement_noise=SIGMA))
    for k, u in run.commands:
        obs.add_input(k, u)
    for s, z in feed:
        obs.process(s, z)
    c, ev = obs.counts, obs.events
    assert c["nan"] == sum(1 for _, z in feed if math.isnan(z))
    assert c["duplicate"] == 1 and c["too_old"] == 1
    assert c["stuck"] >= 1 and c["gated"] >= 1
    assert ev["gaps"] == 1 and ev["reordered"] >= 39
    h = obs.health(now_ns=stamps[-1] + 10_000_000)
    assert h["measurement_age_s"] == pytest.approx(0.01)
    assert h["max_interval_s"] == pytest.approx(0.501, abs=1e-3)
    # and it still follows the plant
    e = obs.estimate()
    assert abs(e.position[0] - run.truth[-1, 0]) < 4 * e.std[0]


def test_late_input_rewinds_to_the_same_result(short_run):
    """Inputs known in advance vs added late (the twin behind the sensor): same final bits."""
    run = short_run
    cfg = ObserverConfig(measurement_noise=SIGMA)
    o1, u1, *_ = run_filter(run, cfg)
    # interleaved the way the live node feeds it when the twin is ahead: same rows, bit for bit
    o2 = Observer(NOM, DT, epoch_ns=EPOCH, config=cfg)
    o3 = Observer(NOM, DT, epoch_ns=EPOCH, config=cfg)
    cmds = list(run.commands)
    ci2 = ci3 = 0
    rows2 = []
    for i in range(len(run.values)):
        k = int(run.steps[i])
        while ci2 < len(cmds) and cmds[ci2][0] <= k:
            o2.add_input(*cmds[ci2])
            ci2 += 1
        rows2.append(o2.process(int(run.stamps_ns[i]), float(run.values[i])))
        # o3: inputs arrive 3 ms after their step (behind the measurements)
        while ci3 < len(cmds) and cmds[ci3][0] + 30 <= k:
            o3.add_input(*cmds[ci3])
            ci3 += 1
        o3.process(int(run.stamps_ns[i]), float(run.values[i]))
    for c in cmds[ci3:]:
        o3.add_input(*c)
    assert [_bits(u) for u in rows2] == [_bits(u) for u in u1]
    assert o3.events["input_rewinds"] > 10
    for o in (o2, o3):
        assert np.array_equal(o._hist.head.x, o1._hist.head.x)
        assert np.array_equal(o._hist.head.C, o1._hist.head.C)


def test_predict_changes_nothing(short_run):
    run = short_run
    obs, *_ = run_filter(run, ObserverConfig(measurement_noise=SIGMA))
    before = obs.estimate()
    p = obs.predict(obs.step + 500)
    after = obs.estimate()
    assert np.array_equal(before.x, after.x) and np.array_equal(before.C, after.C)
    assert p.step == obs.step + 500 and p.std[0] > before.std[0]
    with pytest.raises(ObserverError, match="older"):
        obs.predict(obs.step - 1)
    m = before.covariance.shape[0]
    assert m == 8 and np.array_equal(before.covariance, before.covariance.T)
    assert before.position[0] == before.x[0] and before.velocity[0] == before.x[1]


# --- offline command -----------------------------------------------------------------------
def test_offline_estimate_is_the_live_computation(tmp_path, capsys):
    from dea_twin.cli import main
    from dea_twin.observer.offline import estimate_bag
    n = int(2.0 / DT)
    cmds = sine_commands(n, DT, every=100)
    run = simulate_plant(mismatched_plant(), DT, n, cmds, measure_every=20, noise_std=SIGMA,
                         seed=5, drift=((10000, {"mu_alpha_scale": 0.9}),), epoch_ns=EPOCH)
    rng = np.random.default_rng(3)
    delay = rng.integers(0, 4_000_000, size=len(run.values))
    order = np.argsort(run.stamps_ns + delay, kind="stable")
    vals = run.values.copy()
    vals[50] = math.nan
    cfg = ObserverConfig(measurement_noise=SIGMA, estimate_params=("mu_alpha_scale",))
    bag = tmp_path / "run.mcap"
    st = write_plant_bag(bag, RP, run, order=order, arrival_delay_ns=delay, values=vals,
                         observer=cfg.as_dict(), state_every=200)
    assert st.level == 0
    # the live path: the same Observer calls in arrival order
    live = Observer(NOM, DT, epoch_ns=EPOCH, config=cfg)
    live.add_input(0, 0.0)
    for k, u in cmds:
        live.add_input(k, u)
    rows = [live.process(int(run.stamps_ns[i]), float(vals[i])) for i in order]
    data, res = estimate_bag(bag)
    assert data.observer_config == cfg.as_dict()
    assert len(res.updates) == len(rows)
    assert all(_bits(a) == _bits(b) for a, b in zip(res.updates, rows))
    assert np.array_equal(res.estimates[-1].C, live.estimate().C)
    assert res.observer.counts == live.counts and live.counts["nan"] == 1
    out = tmp_path / "est"
    assert main(["estimate", str(bag), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "measurements" in text and "mismatch status" in text
    for f in ("estimate.csv", "covariance.csv", "innovation.csv", "summary.json", "estimate.png"):
        assert (out / f).stat().st_size > 0
    lines = (out / "innovation.csv").read_text().splitlines()
    assert len(lines) == len(rows) + 1
    first = lines[1].split(",")
    assert float(first[8]) == rows[0].nis           # exact floats in the CSV


def test_estimate_cli_errors(tmp_path, capsys):
    from support.synth import write_synthetic_run
    from dea_twin.cli import main
    assert main(["estimate", str(tmp_path / "none.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dea-twin estimate: error:")
    bag = tmp_path / "twin.mcap"
    write_synthetic_run(bag, n_steps=200, fsync=False)
    assert main(["estimate", str(bag), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "measurement" in err[0]
    assert main(["estimate", str(bag), "--estimate-params", "nope"]) == 2
    assert "estimate_params" in capsys.readouterr().err
