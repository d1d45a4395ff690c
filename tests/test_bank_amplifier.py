"""A bank behind limiting amplifiers: each actuator bit for bit the single twin with the same
limits and commands (states, derivatives, applied voltages, samples, counters, failures), the
lanes' amplifier held to the scalar kernel's, and the checkpoint (full state) carrying the
amplifier's last voltage so that a restore continues exactly as the uninterrupted run."""
import math

import numpy as np
import pytest

from dea_twin import electrical as el
from dea_twin import kernel
from dea_twin.bank.amplifier import amp_lanes
from dea_twin.bank.integrator import FULL_STATE_SIZE, BankIntegrator
from dea_twin.integrate import FixedStepDP5, pure_kernel
from dea_twin.model import P_CAP, pack

DT = 1e-4


def same(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


@pytest.fixture(scope="module")
def lanes(vhb):
    """Current-limited, slew-limited, both, unlimited, and a stiffer current-limited membrane."""
    p = vhb.params
    return [p.replace(amplifier_current_A=2e-4),
            p.replace(amplifier_slew_V_s=4e5),
            p.replace(amplifier_current_A=3e-4, amplifier_slew_V_s=8e5),
            p,
            p.replace(mu_alpha_Pa=p.mu_alpha_Pa * 1.3, amplifier_current_A=1e-4)]


def _commands(n: int, N: int) -> np.ndarray:
    """Steps, a fast sine, a ramp down and a hold: limited, free and back again."""
    t = np.arange(n) * DT
    u = np.zeros((n, N))
    for a in range(N):
        u[:, a] = np.where(t < 0.01, 3000.0 + 100 * a, 0.0)
        u[(t >= 0.01) & (t < 0.03), a] = 2000 + 1500 * np.sin(2 * np.pi * 80 * t[(t >= 0.01)
                                                                              & (t < 0.03)])
        ramp = (t >= 0.03) & (t < 0.04)
        u[ramp, a] = np.linspace(3500, 500, ramp.sum())
        u[t >= 0.04, a] = 1200.0 - 50 * a
    return u


def test_lanes_amplifier_is_the_scalar_amplifier(vhb):
    """amp_lanes is kernel.amp_step (numba and plain) and electrical.amplifier_step, bit for bit,
    lane by lane: limited by slew, by current, free, and with no limit (inf)."""
    p = vhb.params.replace(amplifier_slew_V_s=5e5, amplifier_current_A=2e-4)
    P = pack(p)
    pk = pure_kernel()
    rng = np.random.default_rng(5)
    m = 4000
    lam = rng.uniform(2.5, 6.5, m)
    prev = rng.uniform(-2000, 8000, m)
    cmd = prev + rng.normal(0, 120, m)
    cmd[::7] = prev[::7]                        # a command equal to the last voltage
    d_slew = np.where(np.arange(m) % 5 == 0, math.inf, 5e5 * DT)
    q_max = np.where(np.arange(m) % 3 == 0, math.inf, 2e-4 * DT)
    cap = P[P_CAP] * ((lam * lam) * (lam * lam))
    u, why = amp_lanes(prev, cmd, cap, d_slew, q_max)
    for i in range(m):
        want = kernel.amp_step(prev[i], cmd[i], cap[i], d_slew[i], q_max[i])
        assert (float(u[i]), int(why[i])) == want == pk.amp_step(prev[i], cmd[i], cap[i],
                                                                 d_slew[i], q_max[i]), i
        if math.isfinite(d_slew[i]) and math.isfinite(q_max[i]):
            assert want == el.amplifier_step(prev[i], cmd[i], lam[i], DT, p)
    assert set(why.tolist()) == {0, 1, 2}


def _singles(lanes, u, batches):
    out = []
    for a, p in enumerate(lanes):
        ig = FixedStepDP5(p, DT)
        rs = [ig.advance_held(u[lo:hi, a], stride=3) for lo, hi in batches]
        out.append((ig, rs))
    return out


@pytest.mark.parametrize("route", ["soa", "scalar"])
def test_bank_behind_amplifiers_is_each_single_twin(lanes, route):
    n, N = 500, len(lanes)
    u = _commands(n, N)
    batches = [(0, 37), (37, 38), (38, 260), (260, 500)]
    singles = _singles(lanes, u, batches)
    bank = BankIntegrator(lanes, DT)
    bank.route = route
    assert bank.amplifier is not None
    res = [bank.advance_held(u[lo:hi], stride=3) for lo, hi in batches]
    for a, (ig, rs) in enumerate(singles):
        assert same(bank.get_full_state(a), ig.get_full_state()), a
        assert bank.amplifier.slew_limited_steps[a] == ig.slew_limited_steps, a
        assert bank.amplifier.current_limited_steps[a] == ig.current_limited_steps, a
        for rb, r in zip(res, rs):
            assert same(rb.samples_y[:, a], r.samples_y) and same(rb.samples_u[:, a], r.samples_u)
            assert same(rb.sample_steps, r.sample_steps)
            if lanes[a].amplifier_limited:
                assert same(rb.applied_u[:, a], r.applied_u), a
    # every lane met its limit and got free again; the unlimited one got its commands exactly
    ig_c, ig_s = singles[0][0], singles[1][0]
    assert ig_c.current_limited_steps > 20 and ig_s.slew_limited_steps > 20
    assert same(np.concatenate([r.applied_u[:, 3] for r in res]), u[:, 3])
    assert bank.amplifier.u_last[3] == 0.0 and singles[3][0].u_applied == 0.0


def test_held_commands_and_batch_splits(lanes):
    """Held commands (one per actuator) in batches of every size give the per-step bits."""
    N = len(lanes)
    held = np.array([3000.0, 2500.0, -2800.0, 1000.0, 3500.0])
    ref = BankIntegrator(lanes, DT)
    r_ref = ref.advance_held(np.tile(held, (300, 1)), stride=1)
    bank = BankIntegrator(lanes, DT)
    got = []
    k = 0
    for size in (1, 2, 5, 40, 1, 251):
        got.append(bank.advance_held(held, size, stride=1))
        k += size
    assert k == 300
    for a in range(N):
        assert same(bank.get_full_state(a), ref.get_full_state(a))
        ig = FixedStepDP5(lanes[a], DT)
        r = ig.advance_held(held[a], 300, stride=1)
        assert same(r.samples_y, r_ref.samples_y[:, a])
        assert same(np.concatenate([g.samples_y[:, a] for g in got]), r.samples_y)
        if lanes[a].amplifier_limited:
            assert same(np.concatenate([g.applied_u[:, a] for g in got]), r.applied_u)
    assert np.array_equal(bank.amplifier.counts, ref.amplifier.counts)


def test_python_backend_behind_amplifiers(lanes):
    u = _commands(120, len(lanes))
    a = BankIntegrator(lanes, DT)
    b = BankIntegrator(lanes, DT, backend="python")
    ra, rb = a.advance_held(u, stride=2), b.advance_held(u, stride=2)
    assert same(ra.samples_y, rb.samples_y) and same(ra.applied_u, rb.applied_u)
    for i in range(len(lanes)):
        assert same(a.get_full_state(i), b.get_full_state(i))


def test_a_lane_breaks_down_as_the_single_twin(vhb):
    """A current-limited lane ramped into breakdown fails at the single twin's step, with its
    applied voltage; its counters stop there, the other lanes go on."""
    weak = vhb.params.replace(breakdown_field_V_m=30e6, amplifier_current_A=2e-3)
    ps = [weak, vhb.params.replace(amplifier_slew_V_s=1e6)]
    ig = FixedStepDP5(weak, DT)
    r = ig.advance_held(20_000.0, 400)
    assert r.failure is not None and r.failure.code == kernel.DIELECTRIC_BREAKDOWN
    bank = BankIntegrator(ps, DT)
    rb = bank.advance_held(np.array([20_000.0, 2000.0]), 400)
    f = rb.failures[0]
    assert (f.step, f.code, f.voltage_V) == (r.failure.step, r.failure.code, r.failure.voltage_V)
    assert same(bank.y[0], ig.y) and rb.n_done[0] == r.n_done and rb.n_done[1] == 400
    assert bank.amplifier.current_limited_steps[0] == ig.current_limited_steps
    assert same(rb.applied_u[:r.n_done, 0], r.applied_u)
    assert np.isnan(rb.applied_u[r.n_done:, 0]).all()
    # frozen: later batches leave it (and its amplifier) alone; a reset revives it at rest
    before = bank.get_full_state(0)
    bank.advance_held(np.array([0.0, 0.0]), 50)
    after = bank.get_full_state(0)
    assert same(after[:11], before[:11]) and after[12] == before[12]
    bank.reset(0)
    assert bank.amplifier.u_last[0] == 0.0 and bank.amplifier.counts[:, 0].tolist() == [0, 0]
    assert bank.amplifier.counts[0, 1] == 38      # the other lane: 2 kV and back at 100 V a step


def _ramp_then_hold(ig, *, split: int | None = None):
    """A current-limited 3 kV step, then a fall to 1 kV and back (limited both ways)."""
    u = np.concatenate([np.full(30, 3000.0), np.full(40, 1000.0), np.full(60, 2500.0)])
    if split is None:
        return ig.advance_held(u, stride=1)
    return ig.advance_held(u[:split], stride=1), u[split:]


def test_single_twin_restore_mid_ramp_continues_bit_for_bit(vhb):
    """get_full_state in the middle of a limited ramp, set_full_state on a fresh twin (and on
    the same twin after it moved on): the rest of the run is the uninterrupted one's."""
    p = vhb.params.replace(amplifier_current_A=2e-4, amplifier_slew_V_s=1.5e6)
    whole = FixedStepDP5(p, DT)
    rw = _ramp_then_hold(whole)
    for split in (12, 45, 77):
        ig = FixedStepDP5(p, DT)
        _, rest = _ramp_then_hold(ig, split=split)
        full = ig.get_full_state()
        assert full.shape == (FULL_STATE_SIZE,) and full[12] == ig.u_applied != 0.0
        fresh = FixedStepDP5(p, DT)
        fresh.set_full_state(full)
        assert fresh.u_applied == ig.u_applied
        r = fresh.advance_held(rest, stride=1)
        assert same(r.applied_u, rw.applied_u[split:]), split
        assert same(r.samples_y, rw.samples_y[split:]) and same(fresh.get_full_state(),
                                                                whole.get_full_state())
        ig.advance_held(rest[:9])                   # moves on, then goes back
        ig.set_full_state(full)
        r2 = ig.advance_held(rest, stride=1)
        assert same(r2.samples_y, rw.samples_y[split:]) and same(r2.applied_u, r.applied_u)
    # the 12-entry layout (before the amplifier's voltage) reads it from u_f: exact after a step
    ig = FixedStepDP5(p, DT)
    _, rest = _ramp_then_hold(ig, split=20)
    old = FixedStepDP5(p, DT)
    old.set_full_state(ig.get_full_state()[:12])
    assert old.u_applied == ig.u_applied
    assert same(old.advance_held(rest, stride=1).samples_y, rw.samples_y[20:])
    with pytest.raises(ValueError, match="`full` must have 13 entries"):
        old.set_full_state(np.zeros(11))


def test_bank_checkpoint_carries_the_amplifier(lanes):
    """A bank's full state holds each lane's last amplifier voltage: single twin → bank → single
    twin, and bank → bank, in the middle of limited ramps, continue bit for bit."""
    n, N = 300, len(lanes)
    u = _commands(n, N)
    whole = BankIntegrator(lanes, DT)
    whole.advance_held(u)
    part = BankIntegrator(lanes, DT)
    part.advance_held(u[:7])                # mid-ramp on every limited lane
    fulls = [part.get_full_state(a) for a in range(N)]
    assert all(f[12] != 0.0 for f, p in zip(fulls, lanes) if p.amplifier_limited)
    other = BankIntegrator(lanes, DT, k0=7)
    for a in range(N):
        other.set_full_state(a, fulls[a])
    other.advance_held(u[7:])
    for a in range(N):
        single = part.single(a)
        single.advance_held(u[7:, a])
        assert same(other.get_full_state(a), whole.get_full_state(a)), a
        assert same(single.get_full_state(), whole.get_full_state(a)), a
