"""Re-run a recorded twin from its applied inputs and compare with the recorded ``state``.

``against="twin"`` re-runs :class:`~dea_twin.integrate.FixedStepDP5` with the
recorded parameters, step and initial state on the per-step voltages rebuilt
from the applied-input channel; every recorded ``state`` message must then be
reproduced bit for bit (compared by step index k = (stamp − epoch)/dt).

``against="reference"`` integrates the same held inputs with scipy
(:func:`dea_twin.reference.reference_held`) and reports, per state, the
largest absolute difference and when it occurred.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from . import contract as C
from .cdr import CdrError, decode_joint_state
from ..kernel import ARITHMETIC
from ..runtime.layout import held_voltages, output_topics, output_values, y_from_arrays
from .load import load_twin_bag
from .reader import ScanResult

__all__ = ["ReplayError", "RunData", "load_run", "members", "replay_twin", "replay_reference",
           "replay",
           "STATE_LABELS"]

STATE_LABELS = ("stretch", "stretch_rate", "xi_1", "xi_2", "xi_3")
#: Plausibility bound of a recording: simulated span <= max(1 h, 1e4 x its recorded span)
#: (the kernel runs a few hundred times faster than real time at the usual steps).
_MAX_REPLAY_FLOOR_S = 3600.0
_MAX_SIM_OVER_WALL = 1e4
_FIELDS = ("position", "velocity", "effort")


class ReplayError(ValueError):
    """The bag lacks what replay needs (metadata, applied inputs, states) or is inconsistent."""


@dataclass
class RunData:
    """A recorded run, decoded."""

    scan: ScanResult
    meta: C.RunMetadata
    applied: list[C.AppliedRecord]
    state_steps: np.ndarray                  # (m,) step index of each state message
    state_fields: np.ndarray                 # (m, 3, 4): position, velocity, effort
    notes: list[str] = field(default_factory=list)
    #: output topic role -> (steps (m_t,), values (m_t, n_channels · n_actuators)) as recorded
    outputs: dict = field(default_factory=dict)

    @property
    def state_y(self) -> np.ndarray:
        """Recorded states as y = [λ, dλ/dt, ξ1, ξ2, ξ3], shape (m, 5)."""
        return _y_of(self.state_fields)


def load_run(path) -> RunData:
    """Scan `path` and decode metadata, applied inputs and states."""
    def output_topics_of(first, meta) -> list[str]:
        return [t for t in (_output_topic(first, meta, r) for r in output_topics()) if t]

    bag = load_twin_bag(path, keep=output_topics_of, error=ReplayError,
                        needs="so it cannot be replayed", goal="replay", doing="replaying")
    res, meta, applied, notes = bag.scan, bag.meta, bag.applied, bag.notes
    applied_topic, state_topic = bag.applied_topic, bag.state_topic
    if not applied:
        raise ReplayError(f"{path}: no applied-input records on {applied_topic!r}")
    order = sorted(range(len(applied)), key=lambda i: (applied[i].step, i))
    applied = [applied[i] for i in order]
    if applied[0].event not in C.RESTARTS:
        notes.append("the first applied input is not marked as the start; "
                     "starting from the recorded start state there")
    n_act = max(1, len(meta.bank))
    width = 4 * n_act
    if meta.bank:
        bad = sorted({r.actuator for r in applied if r.actuator >= n_act})
        if bad:
            raise ReplayError(f"{path}: applied inputs for actuator indices {bad}, but the bank "
                              f"has {n_act} actuators")
    elif any(r.actuator for r in applied):
        raise ReplayError(f"{path}: applied inputs name bank actuators, but the metadata "
                          "describes a single twin")
    steps, fields = [], []
    for log_ns, _, data in res.messages.get(state_topic, []):
        try:
            js = decode_joint_state(data)
        except CdrError as exc:
            raise ReplayError(f"{path}: bad state message at log time {log_ns}: {exc}") from None
        if not (len(js.position) == len(js.velocity) == len(js.effort) == width):
            raise ReplayError(f"{path}: state message at stamp {js.stamp_ns} has arrays of "
                              f"lengths {len(js.position)}/{len(js.velocity)}/{len(js.effort)}, "
                              f"expected {width} each")
        k, rem = divmod(js.stamp_ns - meta.epoch_ns, meta.dt_ns)
        if rem or k < 0:
            raise ReplayError(f"{path}: state stamp {js.stamp_ns} ns is not epoch_ns + k*dt_ns "
                              f"(epoch {meta.epoch_ns}, dt {meta.dt_ns} ns)")
        steps.append(k)
        fields.append((js.position, js.velocity, js.effort))
    if not steps:
        raise ReplayError(f"{path}: no state messages on {state_topic!r}")
    st = np.array(steps, dtype=np.int64)
    # a damaged epoch_ns or dt (outside the CRC-checked chunks) can put the states
    # 1e13 steps away: refuse a replay that no recording of this length can need
    logs = [m[0] for m in res.messages.get(state_topic, [])]
    log_span_s = (max(logs) - min(logs)) * 1e-9
    sim_span_s = (int(st.max()) - min(applied[0].step, int(st.min()))) * meta.dt_s
    if sim_span_s > max(_MAX_REPLAY_FLOOR_S, _MAX_SIM_OVER_WALL * log_span_s):
        raise ReplayError(f"{path}: the states span {sim_span_s:.3g} s of simulated time but were "
                          f"recorded over {log_span_s:.3g} s; the run metadata (epoch_ns "
                          f"{meta.epoch_ns}, dt_ns {meta.dt_ns}) looks damaged, so nothing is "
                          "replayed")
    fl = np.array(fields, dtype=np.float64).reshape(-1, 3, width)
    idx = np.argsort(st, kind="stable")
    outputs = {}
    for role, chans in output_topics().items():
        topic = _output_topic(res, meta, role)
        msgs = res.messages.get(topic, []) if topic else []
        if not msgs:
            continue
        o_steps, o_vals = [], []
        for log_ns, _, data in msgs:
            try:
                js = decode_joint_state(data)
            except CdrError as exc:
                raise ReplayError(f"{path}: bad {role} message at log time {log_ns}: {exc}") from None
            k, rem = divmod(js.stamp_ns - meta.epoch_ns, meta.dt_ns)
            if rem or len(js.position) != len(chans) * n_act:
                raise ReplayError(f"{path}: {role} message at stamp {js.stamp_ns} ns does not "
                                  f"hold {len(chans) * n_act} values at a step")
            o_steps.append(k)
            o_vals.append(js.position)
        outputs[role] = (np.array(o_steps, dtype=np.int64),
                         np.array(o_vals, dtype=np.float64).reshape(len(o_steps), -1))
    return RunData(res, meta, applied, st[idx], fl[idx], notes, outputs)


def _output_topic(res: ScanResult, meta: C.RunMetadata, role: str) -> str | None:
    """The recorded topic of an output role: the metadata's topic map, else ``NS/<role>``
    beside the state topic."""
    topic = meta.topics.get(role)
    if topic:
        return topic
    state = meta.topics.get("state") or C.STATE_TOPIC
    guess = state.rsplit("/", 1)[0] + "/" + role
    return guess if res.topic(guess) is not None else None


def members(run: RunData) -> list[tuple[str, RunData]]:
    """A bank's runs, one per actuator, each as a single twin's (name, RunData).

    Each holds the actuator's parameters and initial state, its own applied
    inputs and its four columns of the state messages. The single twin's run
    is ``[("", run)]``.
    """
    if not run.meta.bank:
        return [("", run)]
    out = []
    for i, m in enumerate(run.meta.bank):
        meta = replace(run.meta, params=m.params, y0=m.y0, resolved=m.resolved, bank=(),
                       start_full_state=None)
        applied = [r for r in run.applied if r.actuator == i]
        if not applied:
            raise ReplayError(f"no applied-input records for actuator `{m.name}` (index {i})")
        outs = {}
        for role, (ks, vals) in run.outputs.items():
            n = vals.shape[1] // len(run.meta.bank)
            outs[role] = (ks, np.ascontiguousarray(vals[:, n * i:n * i + n]))
        out.append((m.name, RunData(run.scan, meta, applied, run.state_steps,
                                    np.ascontiguousarray(run.state_fields[:, :, 4 * i:4 * i + 4]),
                                    run.notes, outs)))
    return out


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def replay_twin(run: RunData) -> dict[str, Any]:
    """Re-run the fixed-step twin and compare every state message bit for bit.

    At a step boundary k the records of step k are applied (a reset restores
    the initial state; the last value of a step holds), and the state at k is
    expected with the integrator's y and f and the stresses at the voltage now
    held. The node may also have published the state at k just before the
    records of k were applied (in lockstep a command is picked up at the step
    already published; a paused node republishes its frozen state before a
    reset), so that exact alternative is accepted too. After a model failure
    the state stays frozen until the next reset, as in the node.
    """
    from ..electrical import amplifier_step
    from ..integrate import FixedStepDP5
    from ..model import pack
    meta = run.meta
    P = pack(meta.params)
    applied = run.applied
    integ = FixedStepDP5(meta.params, meta.dt_s, y0=np.array(meta.y0), k0=applied[0].step)
    if meta.start_full_state is not None and applied[0].event == C.EVENT_START:
        integ.set_full_state(np.array(meta.start_full_state))
    ai = 0
    u_hold = applied[0].voltage_V
    failure = None
    failures = []
    n_steps = 0
    m = run.state_steps.size
    expected = np.empty((m, 3, 4))
    before: dict[int, np.ndarray] = {}   # state message at k as it was before k's records

    inputs = np.empty((m, 13))            # y, f, U and (λ, U) of the step before, per message
    prev = np.array([np.nan, np.nan])     # λ and U of the step before integ.k, if it was taken
    before_in: dict[int, np.ndarray] = {}

    def u_now() -> float:
        # the voltage the membrane gets from this step on: behind a limiting amplifier what
        # it makes of the held command from the current state (as the engine publishes)
        if integ.amplifier_limited:
            return amplifier_step(integ.u_applied, u_hold, float(integ._state[0]), integ.dt_s,
                                  meta.params)[0]
        return u_hold

    def arrays() -> np.ndarray:
        return np.array(C.state_arrays(integ._state[:5].tolist(), integ._state[5:10].tolist(),
                                       u_now(), P))

    def now_inputs() -> np.ndarray:
        # y, f, U at this step, then λ and U of the step before it (NaN where there is none:
        # the first step of the run or of a reset), for the step-averaged electrical current
        return np.concatenate([integ._state[:10], [u_now()], prev])

    def take_records(k: int) -> None:
        nonlocal ai, u_hold, failure, prev
        while ai < len(applied) and applied[ai].step <= k:
            r = applied[ai]
            before.setdefault(integ.k, arrays())
            before_in.setdefault(integ.k, now_inputs())
            if r.event == C.EVENT_RESET:
                integ.reset()
                failure = None
                prev = np.array([np.nan, np.nan])
            u_hold = r.voltage_V
            ai += 1

    for i in range(m):
        k = int(run.state_steps[i])
        if k < applied[0].step:
            raise ReplayError(f"state at step {k} precedes the first applied input "
                              f"(step {applied[0].step})")
        while True:
            take_records(integ.k)
            if failure is not None or integ.k >= k:
                break
            nxt = min(k, applied[ai].step if ai < len(applied) else k)
            if nxt == k and k - integ.k > 1:
                nxt = k - 1                 # stop one step short of the state: keep its step before
            if integ.k == k - 1:
                prev = np.array([integ._state[0], u_now()])
            r = integ.advance_held(u_hold, nxt - integ.k)
            n_steps += r.n_done
            if r.failure is not None:
                failure = r.failure
                failures.append(str(failure))
                prev = np.array([np.nan, np.nan])   # a frozen state has no step before it
        expected[i] = arrays()
        inputs[i] = now_inputs()
    got = run.state_fields
    same = (_bits(got) == _bits(expected)).reshape(m, 12).all(axis=1)
    for i in np.nonzero(~same)[0]:
        alt = before.get(int(run.state_steps[i]))
        if alt is not None and (_bits(got[i]) == _bits(alt)).all():
            expected[i] = alt
            inputs[i] = before_in[int(run.state_steps[i])]
            same[i] = True
    outputs = _check_outputs(run, inputs, P)
    with np.errstate(invalid="ignore"):
        diff = np.abs(got - expected)
    state_same = (_bits(run.state_y) == _bits(_y_of(expected))).all(axis=1)
    report: dict[str, Any] = {
        "against": "twin",
        "messages_compared": int(m),
        "steps_replayed": int(n_steps),
        "first_step": int(run.state_steps[0]), "last_step": int(run.state_steps[-1]),
        "bitwise_equal": bool(same.all()),
        "state_bitwise_equal": bool(state_same.all()),
        "mismatched_messages": int((~same).sum()),
        "max_abs_diff": {f: float(np.nanmax(diff[:, j, :], initial=0.0))
                         for j, f in enumerate(_FIELDS)},
        "passed": bool(same.all()) and all(o["bitwise_equal"] for o in outputs.values()),
    }
    if outputs:
        report["outputs"] = outputs
    if not same.all():
        i = int(np.argmin(same))
        neq = (_bits(got[i]) != _bits(expected[i])).reshape(12)
        j, c = np.unravel_index(int(np.argmax(neq)), (3, 4))  # first differing component
        report["first_mismatch"] = {"step": int(run.state_steps[i]),
                                    "t_s": float(run.state_steps[i] * meta.dt_s),
                                    "field": f"{_FIELDS[j]}[{c}]",
                                    "recorded": float(got[i, j, c]),
                                    "replayed": float(expected[i, j, c])}
    if failures:
        report["integrator_failures"] = failures
    return report


def _check_outputs(run: RunData, inputs: np.ndarray, P: np.ndarray) -> dict[str, Any]:
    """Every recorded output-topic message against its channels' formulas, bit for bit, at
    the replayed state, derivative and voltage of the state message of its step."""
    at = {int(k): i for i, k in enumerate(run.state_steps.tolist())}
    report = {}
    for role, (ks, vals) in run.outputs.items():
        rows = [at.get(int(k)) for k in ks.tolist()]
        known = np.array([r is not None for r in rows], dtype=bool)
        idx = np.array([r for r in rows if r is not None], dtype=np.int64)
        want = output_values(role, inputs[idx, :5], inputs[idx, 10], P, inputs[idx, 5:10],
                             prev=(inputs[idx, 11], inputs[idx, 12], run.meta.dt_s))
        same = (_bits(vals[known]) == _bits(want)).all(axis=1)
        report[role] = {"messages_compared": int(known.sum()),
                        "without_state": int((~known).sum()),
                        "bitwise_equal": bool(same.all()),
                        "mismatched_messages": int((~same).sum())}
        if not same.all():
            j = int(np.argmin(same))
            report[role]["first_mismatch"] = {"step": int(ks[known][j]),
                                              "recorded": vals[known][j].tolist(),
                                              "replayed": want[j].tolist()}
            got_bits, want_bits = _bits(vals[known]), _bits(want)
            differ = got_bits != want_bits
            names = [c.name for c in output_topics()[role]]
            report[role]["mismatched_channels"] = [names[c] for c in
                                                   np.nonzero(differ.any(axis=0))[0]]
            # units in the last place between the differing values (as integers: exact)
            report[role]["max_ulps"] = max(
                abs(a - b) for a, b in zip(got_bits[differ].view(np.int64).tolist(),
                                           want_bits[differ].view(np.int64).tolist()))
    return report


def _last_bit_of_the_margin_only(rep: dict[str, Any]) -> bool:
    """True when a twin replay's states all match and every output mismatch is the
    breakdown margin's last bit or two (what numpy's SIMD power gave on AVX-512 CPUs)."""
    reps = list(rep["actuators"].values()) if "actuators" in rep else [rep]
    bad = [o for r in reps for o in r.get("outputs", {}).values() if not o["bitwise_equal"]]
    return (all(r["bitwise_equal"] for r in reps) and bool(bad)
            and all(o["mismatched_channels"] == ["breakdown_margin"] and o["max_ulps"] <= 2
                    for o in bad))


def _y_of(fields: np.ndarray) -> np.ndarray:
    """y of messages stored as (m, 3, 4) [position, velocity, effort] arrays."""
    return y_from_arrays(fields[:, 0, :], fields[:, 1, :])


def replay_reference(run: RunData, tolerance: float, *, rate_tolerance: float | None = None,
                     rtol: float = 1e-10) -> dict[str, Any]:
    """Integrate the held inputs with scipy and compare the recorded states with it.

    `tolerance` bounds the absolute error of the stretches λ, ξ1..3; the rate
    dλ/dt is held to `rate_tolerance` (1/s), by default ``tolerance / dt`` (the
    same bound on the change of λ over one step). A state published one step
    after a voltage jump carries the fixed step's error on the fast mechanical
    mode, which shows mostly in dλ/dt.

    Each span between resets is integrated from the initial state. A state
    stamped exactly at a reset step is compared with whichever of "just before
    the reset" and "the initial state" is nearer (the node may publish either).
    """
    from ..reference import reference_held
    meta = run.meta
    applied = run.applied
    steps = run.state_steps
    k0 = applied[0].step
    k_end = int(steps[-1])
    rec_steps = np.array([r.step for r in applied], dtype=np.int64)
    rec_u = np.array([r.voltage_V for r in applied])
    ks = np.arange(k0, max(k_end, k0))
    u_all = held_voltages(rec_steps, rec_u, ks)
    resets = sorted({k0} | {r.step for r in applied if r.event == C.EVENT_RESET})
    bounds = resets + [k_end + 1]
    got = run.state_y
    err = np.full((steps.size, 5), np.inf)
    start_y = (meta.start_full_state[:5] if meta.start_full_state is not None
               and applied[0].event == C.EVENT_START else meta.y0)
    for s, e in zip(bounds[:-1], bounds[1:]):
        sel = np.nonzero((steps >= s) & (steps <= min(e, k_end)))[0]
        if sel.size == 0:
            continue
        last = int(steps[sel].max())
        y_s = start_y if s == k0 and not any(r.step == k0 and r.event == C.EVENT_RESET
                                             for r in applied) else meta.y0
        # a paused node republishes the same step: integrate to each step once
        uniq, inv = np.unique(steps[sel], return_inverse=True)
        ref = reference_held(meta.params, meta.dt_s, u_all[s - k0:last - k0],
                             uniq * meta.dt_s, k0=s, y0=y_s, rtol=rtol)[inv]
        e_seg = np.abs(got[sel] - ref)
        better = e_seg.max(axis=1) < err[sel].max(axis=1)
        err[sel[better]] = e_seg[better]
    per_state = {}
    for j, name in enumerate(STATE_LABELS):
        i = int(np.argmax(err[:, j]))
        per_state[name] = {"max_abs_error": float(err[i, j]), "step": int(steps[i]),
                           "t_s": float(steps[i] * meta.dt_s)}
    rate_tol = tolerance / meta.dt_s if rate_tolerance is None else float(rate_tolerance)
    passed = True
    for name, v in per_state.items():
        v["tolerance"] = rate_tol if name == "stretch_rate" else tolerance
        err = v["max_abs_error"]
        v["passed"] = bool(math.isfinite(err) and err <= v["tolerance"])
        passed &= v["passed"]
    worst = max(v["max_abs_error"] for k, v in per_state.items() if k != "stretch_rate")
    return {"against": "reference", "messages_compared": int(steps.size),
            "first_step": int(steps[0]), "last_step": k_end,
            "reference": f"scipy DOP853 rtol {rtol:g}", "tolerance": tolerance,
            "rate_tolerance": rate_tol, "max_abs_error": worst,
            "max_abs_error_rate": per_state["stretch_rate"]["max_abs_error"],
            "states": per_state, "passed": bool(passed)}


def _bank_report(against: str, per: dict[str, dict]) -> dict[str, Any]:
    """One report for a bank: each actuator's report under ``actuators``, the worst one named."""
    reps = list(per.values())
    rep: dict[str, Any] = {
        "against": against, "actuators": per, "n_actuators": len(per),
        "messages_compared": reps[0]["messages_compared"],
        "first_step": min(r["first_step"] for r in reps),
        "last_step": max(r["last_step"] for r in reps),
        "passed": all(r["passed"] for r in reps),
        "failed_actuators": [n for n, r in per.items() if not r["passed"]],
    }
    if against == "twin":
        rep["bitwise_equal"] = all(r["bitwise_equal"] for r in reps)
        rep["state_bitwise_equal"] = all(r["state_bitwise_equal"] for r in reps)
        rep["mismatched_messages"] = sum(r["mismatched_messages"] for r in reps)
        rep["steps_replayed"] = sum(r["steps_replayed"] for r in reps)
        rep["max_abs_diff"] = {f: max(r["max_abs_diff"][f] for r in reps) for f in _FIELDS}
        worst = max(per, key=lambda n: (per[n]["mismatched_messages"],
                                        max(per[n]["max_abs_diff"].values())))
        for key in ("first_mismatch", "integrator_failures"):
            if key in per[worst]:
                rep[key] = per[worst][key]
    else:
        worst = max(per, key=lambda n: (not per[n]["passed"], per[n]["max_abs_error"]))
        for key in ("reference", "tolerance", "rate_tolerance", "max_abs_error",
                    "max_abs_error_rate", "states"):
            rep[key] = per[worst][key]
    rep["worst_actuator"] = worst
    return rep


def replay(path, against: str = "twin", tolerance: float = 1e-6,
           rate_tolerance: float | None = None) -> dict[str, Any]:
    """Load and replay `path`; the report dict also carries the bag, notes and metadata.

    `tolerance` (stretches) and `rate_tolerance` (dλ/dt, default tolerance/dt) apply
    to ``against="reference"`` only.
    """
    if against not in ("twin", "reference"):
        raise ValueError(f"`against` must be 'twin' or 'reference', got {against!r}")
    for name, v in (("tolerance", tolerance), ("rate_tolerance", rate_tolerance)):
        if v is None and name == "rate_tolerance":
            continue
        if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
            raise ValueError(f"`{name}` must be a finite number >= 0, got {v!r}")
    run = load_run(path)

    def one(r: RunData) -> dict[str, Any]:
        return (replay_twin(r) if against == "twin"
                else replay_reference(r, float(tolerance), rate_tolerance=rate_tolerance))
    if run.meta.bank:
        rep = _bank_report(against, {name: one(r) for name, r in members(run)})
    else:
        rep = one(run)
    rep["bag"] = str(path)
    rep["complete"] = run.scan.complete
    rep["preset"] = run.meta.preset
    rep["dt_s"] = run.meta.dt_s
    rep["applied_inputs"] = len(run.applied)
    rep["notes"] = list(run.notes)
    rep["kernel_arithmetic"] = run.meta.kernel_arithmetic
    if against == "twin" and not rep["passed"] and run.meta.kernel_arithmetic != ARITHMETIC:
        rep["notes"].append(
            f"recorded with kernel arithmetic {run.meta.kernel_arithmetic}, replayed with "
            f"{ARITHMETIC} (dea_twin.kernel.ARITHMETIC): the states differ in their last bits; "
            "`--against reference` checks their accuracy")
    if against == "twin" and not rep["passed"] and _last_bit_of_the_margin_only(rep):
        rep["notes"].append(
            "only the breakdown margin differs, in its last bits: bags recorded on a CPU with "
            "AVX-512 by dea_twin before 2026-12-24's fix took λ^b from numpy's SIMD power, which "
            "rounds differently from the C library's pow used now; the states are the twin's")
    if not rep["passed"] and run.scan.error and "crc" in run.scan.error.lower():
        # the chunks replayed passed their own CRCs; the failed one covers the records
        # between them, the run metadata (dt, parameters, initial state) among them
        rep["notes"].append("the bag fails a CRC check outside its chunks: the run metadata may "
                            "be damaged, so the mismatch may come from the damage, not the twin")
    return rep
