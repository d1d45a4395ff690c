"""Run the observer over a recorded bag: the same calls as the live node, in the same order.

Input: a twin bag (its ``dea_twin`` metadata record and applied-input channel)
with a ``measurement`` topic (``sensor_msgs/msg/JointState``: the entries named
``stretch`` (λ) and/or ``capacitance`` (F, self-sensing) — or the only entry, taken as
the stretch — of ``position``, stamped when measured; a message with both is two
measurements, stretch first, as in the live node). The
measurements are fed in *file order*, which is the order the recorder received
them, i.e. their arrival order in the live node; every applied-input record is
added first (offline the inputs are all known in advance, which is what the live
node gives the filter whenever the twin's step is ahead of a measurement's stamp;
see ``msgs_doc/observer.md``).

Observer settings: the metadata extra ``observer`` (``ObserverConfig.as_dict()``,
what the live node ran with) when present, else the defaults; explicit
overrides win over both.
"""
from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .. import electrical
from ..runtime.layout import INPUT_COLUMN, JOINT_NAMES, TIME_COLUMN, csv_name, step_time_text
from .filter import Estimate, Observer, ObserverConfig, ObserverError, Update, published_names

__all__ = ["OfflineError", "BagMeasurements", "OfflineResult", "read_bag", "run_observer",
           "estimate_bag", "write_outputs", "plot"]


class OfflineError(ValueError):
    """The bag lacks what the estimate needs; the message says what and how to fix it."""


@dataclass
class BagMeasurements:
    """What the offline estimate reads from a bag."""

    path: str
    meta: Any                                # contract.RunMetadata
    applied: list                            # contract.AppliedRecord, in file order
    #: (stamp_ns, value) for a stretch, (stamp_ns, value, "capacitance") for a capacitance,
    #: in arrival (file) order: the arguments of :meth:`Observer.process`
    measurements: list[tuple]
    topic: str
    observer_config: dict | None
    state_steps: np.ndarray                  # open-loop twin states, when recorded
    state_lambda: np.ndarray
    notes: list[str] = field(default_factory=list)


def _find_measurement_topic(res, topic: str | None) -> str:
    from ..bag import contract as C
    if topic is not None:
        ch = res.topic(topic)
        if ch is None:
            names = sorted({c.topic for c in res.channels.values()})
            raise OfflineError(f"`--topic` {topic!r} is not in the bag (topics: {', '.join(names)})")
        if ch.type_name != C.STATE_TYPE:
            raise OfflineError(f"`--topic` {topic!r} has type {ch.type_name}, "
                               f"expected {C.STATE_TYPE}")
        return topic
    cands = [t for t in res.topics_of_type(C.STATE_TYPE)
             if t.rstrip("/").split("/")[-1] == "measurement"]
    if len(cands) == 1:
        return cands[0]
    if not cands:
        raise OfflineError("the bag has no `measurement` topic (sensor_msgs/msg/JointState); "
                           "record the sensor's topic with the twin, or name it with --topic")
    raise OfflineError(f"several measurement topics ({', '.join(cands)}); choose one with --topic")


def read_bag(path, *, topic: str | None = None, name: str = "stretch",
             capacitance_name: str = "capacitance") -> BagMeasurements:
    """Scan `path` for the metadata, applied inputs, measurements (and open-loop states)."""
    from ..bag.cdr import CdrError, decode_joint_state
    from ..bag.load import load_twin_bag
    found: list[str] = []

    def measurement_topic(first, meta) -> tuple[str]:
        found.append(_find_measurement_topic(first, topic))
        return (found[0],)

    bag = load_twin_bag(path, keep=measurement_topic, error=OfflineError, goal="estimate from",
                        needs="so the estimate lacks the twin's parameters, step and epoch")
    mtopic = found[0]
    res, meta, applied, notes = bag.scan, bag.meta, bag.applied, bag.notes
    state_topic = bag.state_topic
    if not applied:
        notes.append(f"no applied-input records on {bag.applied_topic!r}: assuming 0 V throughout")
    meas: list[tuple] = []
    bad = 0
    for log_ns, _, data in res.messages.get(mtopic, []):
        try:
            js = decode_joint_state(data)
        except CdrError:
            bad += 1
            continue
        got = []
        if name in js.name:
            got.append((js.name.index(name), None))
        if capacitance_name in js.name:
            got.append((js.name.index(capacitance_name), "capacitance"))
        if not got and len(js.position) == 1:
            got.append((0, None))
        if not got or any(i >= len(js.position) for i, _ in got):
            bad += 1
            continue
        for i, kind in got:
            v = float(js.position[i])
            meas.append((int(js.stamp_ns), v) if kind is None else (int(js.stamp_ns), v, kind))
    if bad:
        notes.append(f"{bad} measurement messages without a readable `{name}` or "
                     f"`{capacitance_name}` position skipped")
    if not meas:
        raise OfflineError(f"{path}: no measurements on {mtopic!r}")
    st_steps, st_lam = [], []
    for _, _, data in res.messages.get(state_topic, []):
        try:
            js = decode_joint_state(data)
        except CdrError:
            continue
        k, rem = divmod(js.stamp_ns - meta.epoch_ns, meta.dt_ns)
        if rem == 0 and js.position:
            st_steps.append(k)
            st_lam.append(js.position[0])
    cfg = None
    if "observer" in meta.extra:
        try:
            cfg = json.loads(meta.extra["observer"])
        except (TypeError, json.JSONDecodeError):
            notes.append("the metadata extra `observer` is not JSON; using the defaults")
    return BagMeasurements(str(path), meta, applied, meas, mtopic, cfg,
                           np.array(st_steps, dtype=np.int64), np.array(st_lam), notes)


@dataclass
class OfflineResult:
    """Per processed measurement (arrival order): the update and the estimate after it."""

    observer: Observer
    updates: list[Update]
    estimates: list[Estimate]
    mismatch: list[tuple[int, int | None]]    # (level, since_ns) after each measurement
    wall_s: float


def run_observer(meta, applied: Sequence, measurements: Sequence[tuple],
                 config: ObserverConfig, *, keep_estimates: bool = True) -> OfflineResult:
    """Feed an :class:`Observer` as the live node does and collect its outputs.

    The observer starts from the recording's start state (``meta.y0``, or the
    start full state at its first step) with the twin's parameters, step and
    epoch; all applied inputs are added, then each measurement is processed.
    """
    k0 = meta.first_step
    y0 = (meta.start_full_state[:5] if meta.start_full_state is not None else meta.y0)
    obs = Observer(meta.params, meta.dt_s, dt_ns=meta.dt_ns, epoch_ns=meta.epoch_ns,
                   config=config, y0=y0, k0=k0)
    for r in applied:
        obs.add_input(r.step, r.voltage_V, r.event)
    ups, ests, mm = [], [], []
    t0 = time.perf_counter()
    for m in measurements:     # (stamp_ns, value[, kind])
        ups.append(obs.process(*m))
        if keep_estimates:
            ests.append(obs.estimate())
        mm.append((obs.mismatch.level, obs.mismatch.since_ns))
    return OfflineResult(obs, ups, ests, mm, time.perf_counter() - t0)


def config_for(bag: BagMeasurements, overrides: Mapping[str, Any] | None = None) -> ObserverConfig:
    """The bag's recorded observer settings (or the defaults) with `overrides` applied."""
    base = dict(bag.observer_config or {})
    base.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return ObserverConfig.from_mapping(base)
    except ObserverError as exc:
        raise OfflineError(str(exc)) from None


def estimate_bag(path, *, topic: str | None = None,
                 overrides: Mapping[str, Any] | None = None) -> tuple[BagMeasurements, OfflineResult]:
    """Read `path` and run the observer over it."""
    bag = read_bag(path, topic=topic)
    cfg = config_for(bag, overrides)
    return bag, run_observer(bag.meta, bag.applied, bag.measurements, cfg)


def _f(v) -> str:
    if v is None:
        return ""
    return repr(float(v))


def write_outputs(out_dir, bag: BagMeasurements, res: OfflineResult, *,
                  with_plot: bool = True) -> dict[str, Any]:
    """Write estimate.csv, covariance.csv, innovation.csv, summary.json (and estimate.png).

    Floats are written with ``repr`` (exact round trip), so two runs can be
    compared bit for bit from the files.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    obs = res.observer
    meta = bag.meta
    names = published_names(obs.names)
    m = len(names)
    cols = _csv_names(names)
    with open(out / "estimate.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["seq", "stamp_ns", TIME_COLUMN, "step", *cols, *[f"std_{n}" for n in cols],
                    INPUT_COLUMN, "mismatch"])
        for up, e, (lvl, _) in zip(res.updates, res.estimates, res.mismatch):
            pub = np.concatenate([e.position, e.velocity, e.params])
            w.writerow([up.seq, e.stamp_ns, step_time_text(e.stamp_ns - meta.epoch_ns, 1), e.step,
                        *map(_f, pub), *map(_f, e.std), _f(e.voltage_V),
                        ("OK", "WARN", "ERROR")[lvl]])
    iu = np.triu_indices(m)
    with open(out / "covariance.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["seq", "step", *[f"c_{cols[i]}_{cols[j]}" for i, j in zip(*iu)]])
        for up, e in zip(res.updates, res.estimates):
            w.writerow([up.seq, e.step, *map(_f, e.covariance[iu])])
    with open(out / "innovation.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["seq", "stamp_ns", TIME_COLUMN, "step", "value", "status", "innovation",
                    "variance", "nis", "reapplied", "kind"])
        for up in res.updates:
            w.writerow([up.seq, up.stamp_ns, step_time_text(up.stamp_ns - meta.epoch_ns, 1), up.step,
                        _f(up.value), up.status, _f(up.innovation), _f(up.variance),
                        _f(up.nis), up.reapplied, up.kind])
    health = obs.health()
    summary = {
        "bag": bag.path, "measurement_topic": bag.topic, "measurements": len(res.updates),
        "applied_inputs": len(bag.applied), "dt_s": meta.dt_s, "preset": meta.preset,
        "config": obs.config.as_dict(),
        "config_source": "bag metadata" if bag.observer_config is not None else "defaults",
        "counts": health["counts"], "events": health["events"],
        "mismatch": health["mismatch"], "mismatch_since_ns": health["mismatch_since_ns"],
        "nis_mean": _nanmean([u.nis for u in res.updates if u.status == "accepted"]),
        "published_layout": list(names),
        "final": {n: float(v) for n, v in zip(names, np.concatenate(
            [res.estimates[-1].position, res.estimates[-1].velocity,
             res.estimates[-1].params]))} if res.estimates else {},
        "wall_s": res.wall_s,
        "us_per_measurement": 1e6 * res.wall_s / max(1, len(res.updates)),
        "notes": bag.notes,
        "files": ["estimate.csv", "covariance.csv", "innovation.csv", "summary.json"],
    }
    if with_plot and res.estimates:
        plot(out / "estimate.png", bag, res)
        summary["files"].append("estimate.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    return summary


def _csv_names(published: Sequence[str]) -> list[str]:
    """CSV columns of the published vector: the contract's channel names for the states
    (``lambda, xi1, .., dlambda, dxi1, ..``), the parameter scales as they are."""
    rates = {f"{j}_rate": j for j in JOINT_NAMES}
    out = []
    for n in published:
        if n in JOINT_NAMES:
            out.append(csv_name(n, "position"))
        elif n in rates:
            out.append(csv_name(rates[n], "velocity"))
        else:
            out.append(n)
    return out


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return str(o)


def _nanmean(v) -> float | None:
    a = np.array(v, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def plot(path, bag: BagMeasurements, res: OfflineResult) -> None:
    """Measured and estimated stretch with ±2σ, ξ_i with ±2σ, NIS window and status, parameters."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    meta = bag.meta
    obs = res.observer
    t0 = meta.epoch_ns
    est = res.estimates
    te = np.array([(e.stamp_ns - t0) * 1e-9 for e in est])
    order = np.argsort(te, kind="stable")
    te = te[order]
    pos = np.array([e.position for e in est])[order]
    std = np.array([e.std for e in est])[order]
    ups = res.updates
    tm = np.array([(u.stamp_ns - t0) * 1e-9 for u in ups])
    # a capacitance is drawn as the stretch it means, λ = (C·H/(εL²))^(1/4)
    cap0 = float(electrical.capacitance(1.0, meta.params))
    zm = np.array([u.value if u.kind == "stretch" else (u.value / cap0) ** 0.25 for u in ups])
    taken = np.array([u.taken for u in ups])
    p = obs.p
    nrow = 4 if p else 3
    fig, ax = plt.subplots(nrow, 1, figsize=(10, 2.6 * nrow), sharex=True)
    a = ax[0]
    stride = max(1, len(tm) // 4000)
    a.plot(tm[taken][::stride], zm[taken][::stride], ".", ms=2, color="0.6", label="measured")
    if (~taken).any():
        bad = ~taken & np.isfinite(zm)
        a.plot(tm[bad], zm[bad], "x", ms=4, color="red", label="refused")
    if bag.state_steps.size:
        a.plot(bag.state_steps * meta.dt_s + 0.0, bag.state_lambda, "-", lw=0.8, color="tab:green",
               label="open-loop twin")
    a.plot(te, pos[:, 0], "-", lw=1.0, color="tab:blue", label="estimate")
    a.fill_between(te, pos[:, 0] - 2 * std[:, 0], pos[:, 0] + 2 * std[:, 0], color="tab:blue",
                   alpha=0.25, lw=0, label="±2σ")
    a.set_ylabel("stretch λ")
    a.legend(loc="best", fontsize=7, ncol=3)
    a = ax[1]
    for i, c in enumerate(("tab:orange", "tab:purple", "tab:brown")):
        a.plot(te, pos[:, 1 + i], "-", lw=1.0, color=c, label=f"ξ{i + 1}")
        a.fill_between(te, pos[:, 1 + i] - 2 * std[:, 1 + i], pos[:, 1 + i] + 2 * std[:, 1 + i],
                       color=c, alpha=0.2, lw=0)
    a.set_ylabel("viscous stretch ξ_i (±2σ)")
    a.legend(loc="best", fontsize=7, ncol=3)
    a = ax[2]
    W = obs.config.nis_window
    nis = np.array([min(u.nis, obs.config.gate_nis) if u.status in ("accepted", "recovered",
                                                                      "gated") else np.nan
                    for u in ups])
    ok = np.isfinite(nis)
    if ok.sum() >= W:
        cs = np.cumsum(np.where(ok, nis, 0.0))[ok]
        wm = (cs[W - 1:] - np.concatenate([[0.0], cs[:-W]])) / W
        a.plot(tm[ok][W - 1:], wm, lw=1.0, color="k", label=f"NIS, mean of {W}")
    from .health import nis_bounds
    lo, hi = nis_bounds(W, obs.config.warn_alpha)
    hi_e = nis_bounds(W, obs.config.error_alpha)[1]
    a.axhline(1.0, color="0.5", lw=0.5)
    a.axhline(hi, color="orange", lw=0.8, ls="--", label="WARN bound")
    a.axhline(lo, color="orange", lw=0.8, ls=":")
    a.axhline(hi_e, color="red", lw=0.8, ls="--", label="ERROR bound")
    lv = np.array([m[0] for m in res.mismatch])
    for level, col in ((1, "orange"), (2, "red")):
        sel = lv == level
        if sel.any():
            a.fill_between(tm, 0, 1, where=sel, transform=a.get_xaxis_transform(), color=col,
                           alpha=0.15, lw=0)
    a.set_yscale("log")
    a.set_ylabel("NIS window mean")
    a.legend(loc="best", fontsize=7, ncol=3)
    if p:
        a = ax[3]
        par = np.array([e.params for e in est])[order]
        pstd = np.array([e.params_std for e in est])[order]
        for j, name in enumerate(obs.names):
            a.plot(te, par[:, j], lw=1.0, label=name)
            a.fill_between(te, par[:, j] - 2 * pstd[:, j], par[:, j] + 2 * pstd[:, j], alpha=0.2,
                           lw=0)
        a.set_ylabel("parameter scale (±2σ)")
        a.legend(loc="best", fontsize=7)
    ax[-1].set_xlabel("time since the twin's epoch (s)")
    fig.suptitle(f"observer over {Path(bag.path).name}: {len(ups)} measurements, "
                 f"status {obs.mismatch.name}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
