"""The amplifier in front of a bank: each actuator's membrane voltage, step by step, as the single twin's.

A single twin behind a limiting amplifier (:func:`dea_twin.kernel.run_amp`) takes each step with
the voltage ``amp_step(U_{k−1}, U_cmd,k, C(λ_k), S·dt, I_max·dt)`` held, C(λ_k) = P_CAP·λ_k⁴ at the
step's start. :class:`BankAmplifier` computes that voltage for every actuator with the same
operations, elementwise (:func:`amp_lanes`, a copy of :func:`dea_twin.kernel.amp_step` that
``tests/test_bank_amplifier.py`` holds to it and to :func:`dea_twin.electrical.amplifier_step`),
and steps the bank with those voltages held through the bank's own held-voltage path. Each
actuator is then bit for bit the single twin with the same parameters and commands.

Where the voltage of a step needs the stretch at its start (an actuator with a current limit
whose command differs from its last voltage), the bank advances one step at a time; elsewhere
the voltages of many steps are known in advance (a slew limit alone needs no state; a command
equal to the last voltage passes unchanged) and go to the bank in one batch. An actuator
without limits gets its command exactly, as without an amplifier.

State per actuator: the voltage applied over its last step (0 after a reset, as the single
twin's :attr:`~dea_twin.integrate.FixedStepDP5.u_applied`; actuators without limits keep 0)
and the steps spent slew- and current-limited since the last reset.
"""
from __future__ import annotations

import math

import numpy as np

from ..model import P_CAP, pack

__all__ = ["BankAmplifier", "amp_lanes"]

#: Codes of what limited a step, as :func:`dea_twin.kernel.amp_step` returns them.
_FREE, _SLEW, _CURRENT = 0, 1, 2


def amp_lanes(u_prev, u_cmd, cap, d_slew, q_max):
    """:func:`dea_twin.kernel.amp_step` over arrays: (U_k, 0 free | 1 slew | 2 current) per lane.

    Δ = min(S·dt, I_max·dt / C) chosen by the same comparison, U_k = U_{k−1} ± Δ where the
    command lies beyond, else the command itself: the scalar function's operations, so the
    same bits (``inf`` limits: the command exactly).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        d_cur = q_max / cap
    slew = d_slew <= d_cur
    d = np.where(slew, d_slew, d_cur)
    diff = u_cmd - u_prev
    up = diff > d
    down = diff < -d
    u = np.where(up, u_prev + d, np.where(down, u_prev - d, u_cmd))
    why = np.where(up | down, np.where(slew, _SLEW, _CURRENT), _FREE)
    return u, why


class BankAmplifier:
    """The amplifiers of a bank's actuators (one per actuator; unlimited ones pass the command).

    Parameters
    ----------
    params_list : sequence of Params
        The bank's parameters; ``amplifier_slew_V_s`` / ``amplifier_current_A`` of each.
    dt_s : float
        The bank's step (s).
    """

    def __init__(self, params_list, dt_s: float) -> None:
        self.n = N = len(params_list)
        inf = math.inf
        self.d_slew = np.array([inf if p.amplifier_slew_V_s is None else p.amplifier_slew_V_s * dt_s
                                for p in params_list])
        self.q_max = np.array([inf if p.amplifier_current_A is None
                               else p.amplifier_current_A * dt_s for p in params_list])
        self.cap_coef = np.array([pack(p)[P_CAP] for p in params_list])
        #: Actuators behind a limiting amplifier.
        self.limited = np.array([p.amplifier_limited for p in params_list], dtype=bool)
        self._current = np.isfinite(self.q_max)
        #: The voltage (V) applied over each actuator's last step (0: none since a reset).
        self.u_last = np.zeros(N)
        #: Steps taken slew-limited ([0]) and current-limited ([1]) per actuator since its reset.
        self.counts = np.zeros((2, N), dtype=np.int64)

    # -- state --------------------------------------------------------------------------
    def reset(self, lanes) -> None:
        """Actuators `lanes` (indices) back at rest: 0 V last applied, counters cleared."""
        self.u_last[lanes] = 0.0
        self.counts[:, lanes] = 0

    def set_last(self, lane: int, u_applied: float) -> None:
        """Set the voltage applied over actuator `lane`'s last step (a restored full state)."""
        self.u_last[lane] = u_applied if self.limited[lane] else 0.0

    @property
    def slew_limited_steps(self) -> np.ndarray:
        return self.counts[0].copy()

    @property
    def current_limited_steps(self) -> np.ndarray:
        return self.counts[1].copy()

    def _cap(self, lam: np.ndarray) -> np.ndarray:
        l2 = lam * lam
        return self.cap_coef * (l2 * l2)

    def applied(self, lam: np.ndarray, u_cmd: np.ndarray) -> np.ndarray:
        """The voltage each membrane gets over the next step under the held commands `u_cmd`,
        from the stretches `lam` at its start (what :meth:`advance` applies next)."""
        u, _ = amp_lanes(self.u_last, np.asarray(u_cmd, dtype=np.float64), self._cap(lam),
                         self.d_slew, self.q_max)
        return u

    # -- stepping ---------------------------------------------------------------------------
    def advance(self, bank, u: np.ndarray, per_step: bool, n: int, stride: int):
        """Advance `bank` by `n` steps behind the amplifiers (validated arguments of
        :meth:`~dea_twin.bank.integrator.BankIntegrator.advance_held`: `u` of shape (1, N)
        held, or (n, N) per step). Returns its BankResult for the whole batch, with
        ``applied_u`` (n, N): what each membrane got over each step it took (NaN elsewhere)."""
        from .integrator import BankResult
        applied = np.full((n, self.n), math.nan)
        parts = []
        i = 0
        while i < n:
            j, u_chunk, why = self._chunk(bank, u, per_step, i, n)
            r = bank._advance_held(u_chunk, True, j - i, stride)
            parts.append(r)
            self._commit(u_chunk, why, r.n_done, applied[i:j])
            i = j
        if len(parts) <= 1:
            r = parts[0] if parts else bank._advance_held(u, per_step, 0, stride)
            r.applied_u = applied
            return r
        failures = {}
        for r in parts:
            failures.update(r.failures)
        return BankResult(
            n, np.sum([r.n_done for r in parts], axis=0), failures,
            np.concatenate([r.samples_y for r in parts]),
            np.concatenate([r.samples_u for r in parts]),
            np.concatenate([r.sample_steps for r in parts]), applied)

    def _chunk(self, bank, u, per_step, i, n):
        """Steps i .. j−1 whose voltages are known from the state at step i: (j, voltages (j − i,
        N), what limited them (same shape; None: nothing))."""
        active = self.limited & (bank.status == 0)    # frozen actuators take no steps
        prev = self.u_last.copy()
        cap = None
        rows, whys = [], []
        j = i
        while j < n:
            cmd = u[j] if per_step else u[0]
            settled = ~active | (cmd == prev)
            if settled.all():
                # every command equals its last voltage: passed unchanged, for as long as
                # the commands of the limited actuators stay there
                if per_step:
                    same = (u[j:, active] == prev[active]).all(axis=1)
                    m = n - j if same.all() else int(np.argmin(same))
                    rows.append(u[j:j + m])
                else:
                    m = n - j
                    rows.append(np.broadcast_to(u[0], (m, self.n)))
                whys.append(None)
                j += m
                continue
            if j > i and (active & self._current & ~settled).any():
                break   # a current limit needs the stretch at this step's start
            if cap is None:
                cap = self._cap(bank.y[:, 0])    # the stretches at step i
            uj, wj = amp_lanes(prev, cmd, cap, self.d_slew, self.q_max)
            rows.append(uj[None, :])
            whys.append(wj[None, :])
            prev = uj
            j += 1
        if len(rows) == 1:
            return j, np.ascontiguousarray(rows[0]), whys[0]
        why = np.concatenate([np.zeros((r.shape[0], self.n), dtype=np.int64) if w is None else w
                              for r, w in zip(rows, whys)])
        return j, np.ascontiguousarray(np.concatenate(rows)), why

    def _commit(self, u_chunk, why, n_done, applied_out) -> None:
        """Keep what the steps each actuator took did: its last voltage and its counters."""
        m = u_chunk.shape[0]
        if (n_done == m).all():
            applied_out[...] = u_chunk
            lanes = self.limited
            self.u_last[lanes] = u_chunk[m - 1, lanes]
            took = None
        else:
            took = np.arange(m)[:, None] < n_done[None, :]
            applied_out[took] = u_chunk[took]
            lanes = np.flatnonzero(self.limited & (n_done > 0))
            self.u_last[lanes] = u_chunk[n_done[lanes] - 1, lanes]
        if why is None:
            return
        w = np.where(self.limited if took is None else took & self.limited, why, _FREE)
        self.counts[0] += np.count_nonzero(w == _SLEW, axis=0)
        self.counts[1] += np.count_nonzero(w == _CURRENT, axis=0)
