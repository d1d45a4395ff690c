"""``dea-twin demo --observe``: the twin follows a drifting "plant" through a noisy sensor.

One process runs the twin node with ``estimator:=true`` (real time), a waveform
driver on ``voltage_cmd``, a *plant* (a second twin with hidden parameter drift:
μ_α drops to 80 % halfway through by default), and a client. The plant is
integrated under the voltages the twin applied (the engine's applied-input
records) and measured every 1/`measurement_rate` s with Gaussian noise; each
measurement is published on ``measurement`` about 10 ms after its stamp, the way
a sensor's message arrives. The client receives ``estimate``,
``estimate_covariance``, ``innovation``, ``state`` and ``/diagnostics`` over ROS.

The output folder gets ``estimate.csv`` (per estimate: stamp, plant truth,
estimate and σ of λ, ξ1..3 and the tracked scales), ``summary.json`` and
``observe.rrd`` (Rerun: λ of the plant, the estimate ±2σ and the open-loop twin;
ξ_i with their ±2σ bands; the NIS window mean against its χ² bounds and the
mismatch status; the scales ±2σ when tracked).
"""
from __future__ import annotations

import csv
import json
import math
import threading
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..runtime.layout import JOINT_NAMES, TIME_COLUMN, csv_name, positions_of, step_time_text
from ..runtime.stop import SignalStop

from .demo import (LiveStatus, _clean, close_demo_graph, default_out_dir, kernel_notice,
                   relative_outputs, say_interrupted, spin_demo_graph)

__all__ = ["run_observe_demo", "analyse", "DEFAULT_OBSERVE_WAVEFORM"]

DEFAULT_OBSERVE_WAVEFORM = "sine:offset=2000,amplitude=1000,freq=0.5"
_LAG_S = 0.01


class _Tap:
    """A sink of the twin (dispatcher thread): its applied inputs, the newest state step, and
    ``(stamp_ns, λ)`` of every state it published: the open-loop twin, lossless (the best-effort
    ``state`` topic drops states when the in-process client falls behind)."""

    def __init__(self) -> None:
        from ..runtime.sinks import CallbackSink
        self.cv = threading.Condition()
        self.applied: list = []
        self.state_step = -1
        self.states: list[tuple[int, float]] = []

        def on_applied(rec):
            with self.cv:
                self.applied.append(rec)

        def on_sample(rec):
            with self.cv:
                self.state_step = max(self.state_step, rec.step)
                self.states.append((rec.stamp_ns, rec.y[0]))
                self.cv.notify_all()
        self.sink = CallbackSink(on_applied=on_applied, on_sample=on_sample, sample_period_s=0.0)


class _Client:
    def __init__(self, node, ns: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        rel = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.est: list = []
        self.cov: list = []
        self.inn: list = []
        self.diag: list = []
        self.twin = f"{ns}/dea_twin: estimator"
        node.create_subscription(JointState, f"{ns}/estimate", self._on_est, rel)
        node.create_subscription(Float64MultiArray, f"{ns}/estimate_covariance",
                                 lambda m: self.cov.append(np.asarray(m.data)), rel)
        node.create_subscription(Float64MultiArray, f"{ns}/innovation",
                                 lambda m: self.inn.extend(np.asarray(m.data).reshape(-1, 3)), rel)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.pub = node.create_publisher(JointState, f"{ns}/measurement",
                                         QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))

    @staticmethod
    def _ns(m) -> int:
        return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec

    def _on_est(self, m) -> None:
        self.est.append((self._ns(m), list(m.name), np.asarray(m.position)))

    def _on_diag(self, m) -> None:
        for s in m.status:
            if s.name == self.twin:
                self.diag.append((time.monotonic(), s.level[0] if isinstance(s.level, bytes)
                                  else int(s.level), s.message, {kv.key: kv.value for kv in s.values}))


def _wait_estimator_done(twin, col: "_Client", n_sent: int, stop: threading.Event,
                         timeout_s: float = 30.0) -> bool:
    """Wait until the estimator has taken all `n_sent` measurements, the client has its
    last estimate, and a diagnostics message has arrived after that (bounded).

    On a loaded machine the estimator and the client's callbacks run seconds behind the
    plant; a fixed pause left the mismatch status after the drift unseen.
    """
    t_end = time.monotonic() + timeout_s
    done_at = None
    while not stop.is_set() and time.monotonic() < t_end:
        if done_at is None:
            h = twin._estimator.sink.health(None)
            taken = sum(h[0]["counts"].values()) if h else 0
            newest = h[0]["last_stamp_ns"] if h else None
            if taken >= n_sent and (newest is None or (col.est and col.est[-1][0] >= newest)):
                done_at = time.monotonic()
        elif any(d[0] > done_at for d in col.diag):
            return True
        time.sleep(0.02)
    return False


def _feed(plant, tap: _Tap, pub, epoch_ns: int, dt_ns: int, end_step: int, stop: threading.Event,
          truth: dict, lag_steps: int, capacitance=None) -> None:
    """Run the plant behind the twin, publishing a measurement per sample (a thread).

    `capacitance`: None (the stretch is measured), or ``(params, σ_C, rng)``: the plant's
    capacitance C(λ) (F) with Gaussian noise σ_C is measured instead (self-sensing).
    """
    from ..electrical import capacitance as cap_of
    from sensor_msgs.msg import JointState
    seen = 0
    while not stop.is_set() and plant.integ.k < end_step:
        k = plant.integ.k
        with tap.cv:
            tap.cv.wait_for(lambda: tap.state_step >= k + lag_steps + plant.every or stop.is_set(),
                            0.5)
            known = tap.state_step
            new = tap.applied[seen:]
            seen = len(tap.applied)
        for a in new:
            plant.add_input(a.step, a.voltage_V)
        for step, value, y, scales in plant.advance_to(min(end_step, known - lag_steps)):
            stamp = epoch_ns + step * dt_ns
            truth[stamp] = (y, scales)
            m = JointState()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            if capacitance is None:
                m.name, m.position = ["stretch"], [value]
            else:
                P, sigma_c, rng = capacitance
                m.name = ["capacitance"]
                m.position = [float(cap_of(float(y[0]), P) + sigma_c * rng.standard_normal())]
            pub.publish(m)


def analyse(est, cov, truth: dict, state: Sequence, *, estimate_params: Sequence[str],
            drift_stamp_ns: int, epoch_ns: int) -> dict:
    """Errors of the estimate against the plant's truth, before and after the drift.

    `est`: ``[(stamp_ns, names, position)]``, `cov`: the covariance data in the same
    order; `truth`: ``{stamp_ns: (y, scales)}``; `state`: the open-loop twin's
    ``[(stamp_ns, λ)]``. Returns the figures of ``summary.json``.
    """
    m = 8 + len(estimate_params)
    rows = []
    for (stamp, _, pos), c in zip(est, cov):
        if stamp not in truth or c.size != m * m:
            continue
        y, scales = truth[stamp]
        sd = np.sqrt(np.maximum(np.diag(c.reshape(m, m)), 0.0))
        rows.append((stamp, y, pos, sd, scales))
    ol = dict(state)
    out: dict = {"estimates_compared": len(rows)}
    for label, sel in (("before_drift", lambda s: s < drift_stamp_ns),
                       ("after_drift", lambda s: s >= drift_stamp_ns + int(0.5e9))):
        part = [r for r in rows if sel(r[0])]
        if not part:
            out[label] = None
            continue
        true = positions_of([r[1] for r in part])
        got = np.array([r[2][:4] for r in part])
        sd = np.array([r[3][:4] for r in part])
        err = got - true
        within = (np.abs(err) <= 2 * sd).mean(axis=0)
        d = {"n": len(part),
             "lambda_rms_error": float(np.sqrt(np.mean(err[:, 0] ** 2))),
             "lambda_mean_sigma": float(np.mean(sd[:, 0])),
             "within_2sigma": {k: float(v) for k, v in zip(("lambda", "xi_1", "xi_2", "xi_3"),
                                                           within)},
             "xi_rms_error": [float(np.sqrt(np.mean(err[:, i] ** 2))) for i in (1, 2, 3)]}
        # the open-loop twin against the plant at every plant sample of the window that a
        # published state shares (not only at the estimates' stamps: an estimator behind the
        # plant publishes one estimate per pass)
        common = [(lam, truth[t][0][0]) for t, lam in ol.items() if t in truth and sel(t)]
        if common:
            c = np.array(common)
            d["open_loop_lambda_rms_error"] = float(np.sqrt(np.mean((c[:, 0] - c[:, 1]) ** 2)))
            d["open_loop_n"] = len(common)
        for j, name in enumerate(estimate_params):
            vals = np.array([r[2][4 + j] for r in part])
            truth_j = np.array([r[4].get(name, 1.0) for r in part])
            d[name] = {"final": float(vals[-1]), "final_sigma": float(part[-1][3][8 + j]),
                       "truth": float(truth_j[-1]),
                       "within_2sigma": float((np.abs(vals - truth_j)
                                               <= 2 * np.array([r[3][8 + j] for r in part])).mean())}
        out[label] = d
    return out


def _nis_status(nis: np.ndarray, window: int, warn_alpha: float, error_alpha: float, gate: float):
    """The window mean and mismatch level after each innovation row (as the filter computes
    them; rows without a NIS — refused before the test — are skipped)."""
    from ..observer import health as H
    st = H.MismatchState()
    buf = np.zeros(window)
    n = 0
    means, levels = np.full(nis.size, np.nan), np.zeros(nis.size)
    for i, v in enumerate(nis):
        if math.isfinite(v):
            buf[n % window] = min(v, gate)
            n += 1
            mean = H.window_mean(buf) if n >= window else math.nan
            st = H.mismatch_step(st, mean, min(n, window), window, 0, warn_alpha=warn_alpha,
                                 error_alpha=error_alpha)
        means[i], levels[i] = st.window_mean, st.level
    return means, levels


def _write_rrd(path: Path, *, est, cov, truth, state, inn_t, nis_mean, levels, bounds,
               estimate_params, epoch_ns, drift_s, drift_label) -> None:
    import rerun as rr
    import rerun.blueprint as rrb

    from ..viz.writer import _time
    rec = rr.RecordingStream("dea_twin_observe")
    rec.save(str(path))
    m = 8 + len(estimate_params)
    pairs = [(s, p, c.reshape(m, m)) for (s, _, p), c in zip(est, cov) if c.size == m * m]
    t = np.array([(s - epoch_ns) * 1e-9 for s, _, _ in pairs])
    P = np.array([p for _, p, _ in pairs]).reshape(-1, len(pairs[0][1]) if pairs else 4)
    SD = np.array([np.sqrt(np.maximum(np.diag(c), 0)) for _, _, c in pairs]).reshape(-1, m)
    ts = sorted(truth)
    tt = np.array([(s - epoch_ns) * 1e-9 for s in ts])
    Y = np.array([truth[s][0] for s in ts]).reshape(-1, 5)

    def series(path_, name, colour, x, v, width=1.5):
        rec.log(path_, rr.SeriesLines(names=name, colors=[colour], widths=[width]), static=True)
        if len(x):
            rec.send_columns(path_, indexes=_time(x), columns=rr.Scalars.columns(scalars=v))

    series("observe/stretch/plant", "plant λ (truth)", (20, 20, 20), tt, Y[:, 0], 2.0)
    if state:
        so = np.array(state)
        series("observe/stretch/open_loop", "open-loop twin λ", (230, 120, 30),
               (so[:, 0] - epoch_ns) * 1e-9, so[:, 1])
    blue, band = (40, 120, 220), (140, 180, 240)
    series("observe/stretch/estimate", "estimate λ̂", blue, t, P[:, 0], 2.0)
    series("observe/stretch/plus_2sigma", "λ̂ + 2σ", band, t, P[:, 0] + 2 * SD[:, 0], 1.0)
    series("observe/stretch/minus_2sigma", "λ̂ − 2σ", band, t, P[:, 0] - 2 * SD[:, 0], 1.0)
    for i in (1, 2, 3):
        root = f"observe/xi_{i}"
        series(f"{root}/plant", f"plant ξ{i} (truth)", (20, 20, 20), tt, Y[:, 1 + i], 2.0)
        series(f"{root}/estimate", f"estimate ξ{i}", (200, 60, 60), t, P[:, i], 2.0)
        series(f"{root}/plus_2sigma", f"ξ{i} + 2σ", (240, 160, 160), t, P[:, i] + 2 * SD[:, i], 1.0)
        series(f"{root}/minus_2sigma", f"ξ{i} − 2σ", (240, 160, 160), t, P[:, i] - 2 * SD[:, i],
               1.0)
    lo, hi, he = bounds
    series("observe/nis/window_mean", "NIS window mean", blue, inn_t, nis_mean, 2.0)
    for key, name, v, colour in (("warn_low", "χ² WARN bound (low)", lo, (150, 150, 150)),
                                 ("warn_high", "χ² WARN bound", hi, (230, 160, 30)),
                                 ("error", "χ² ERROR bound", he, (220, 40, 40))):
        series(f"observe/nis/{key}", name, colour, inn_t, np.full(len(inn_t), v), 1.0)
    series("observe/mismatch/level", "mismatch status (0 OK, 1 WARN, 2 ERROR)", (220, 40, 40),
           inn_t, levels, 2.0)
    series("observe/mismatch/drift", f"plant drift ({drift_label}) active", (20, 20, 20), tt,
           (tt >= drift_s).astype(float), 1.0)
    views = [rrb.TimeSeriesView(origin="observe/stretch",
                                name="stretch λ: plant, estimate ±2σ, open-loop twin"),
             rrb.Horizontal(*(rrb.TimeSeriesView(origin=f"observe/xi_{i}",
                                                 name=f"ξ{i}: plant, estimate ±2σ")
                              for i in (1, 2, 3))),
             rrb.Horizontal(rrb.TimeSeriesView(origin="observe/nis",
                                               name="NIS window mean vs χ² bounds"),
                            rrb.TimeSeriesView(origin="observe/mismatch",
                                               name="mismatch status and the plant's drift"))]
    for j, name in enumerate(estimate_params):
        root = f"observe/params/{name}"
        truth_j = np.array([truth[s][1].get(name, 1.0) for s in ts])
        series(f"{root}/plant", f"plant {name}", (20, 20, 20), tt, truth_j, 2.0)
        series(f"{root}/estimate", f"estimate {name}", (40, 170, 90), t, P[:, 4 + j], 2.0)
        series(f"{root}/plus_2sigma", "+2σ", (150, 210, 170), t, P[:, 4 + j] + 2 * SD[:, 8 + j])
        series(f"{root}/minus_2sigma", "−2σ", (150, 210, 170), t, P[:, 4 + j] - 2 * SD[:, 8 + j])
        views.append(rrb.TimeSeriesView(origin=root, name=f"{name}: plant, estimate ±2σ"))
    rec.send_blueprint(rrb.Blueprint(rrb.Vertical(*views), collapse_panels=True))
    rec.flush()
    rec.disconnect()


def run_observe_demo(*, duration_s: float = 20.0, waveform_spec: str | None = None,
                     out_dir: Path | None = None, preset: str | None = None,
                     params_file: str | None = None, drive_rate_hz: float = 500.0,
                     measurement_rate_hz: float = 200.0, noise_std: float = 1e-3,
                     drift_at_s: float | None = None, drift: dict | None = None,
                     estimate_params: Sequence[str] = ("mu_alpha_scale",), seed: int = 0,
                     self_sensing: bool = False, capacitance_noise_rel: float = 1e-3,
                     namespace: str = "/dea_observe", print_fn=print) -> int:
    """Run the observer demo; returns 0, or 130 when interrupted (files are still written)."""
    import rclpy
    import rclpy.signals
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ..config import resolve
    from ..observer.filter import ObserverConfig, ObserverError
    from ..observer.health import nis_bounds
    from ..observer.plant import LivePlant
    from ..signals import parse_waveform
    from .driver import WaveformDriver
    from .twin_node import DeaTwinNode

    spec = waveform_spec or DEFAULT_OBSERVE_WAVEFORM
    wave = parse_waveform(spec)
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"`--duration` must be positive, got {duration_s!r}")
    if not (math.isfinite(measurement_rate_hz) and 0 < measurement_rate_hz <= 2000):
        raise ValueError(f"`--measurement-rate` must be in (0, 2000] Hz, got {measurement_rate_hz!r}")
    drift_at_s = 0.5 * duration_s if drift_at_s is None else float(drift_at_s)
    if not (0 <= drift_at_s < duration_s):
        raise ValueError(f"`--drift-at` must be in [0, duration) = [0, {duration_s:g}), "
                         f"got {drift_at_s:g}")
    drift = dict(drift or {"mu_alpha_scale": 0.8})
    try:
        cfg = ObserverConfig(measurement_noise=noise_std, estimate_params=tuple(estimate_params),
                             capacitance_noise_rel=capacitance_noise_rel)
    except ObserverError as exc:
        raise ValueError(str(exc)) from None
    rp = resolve(preset, params_file)
    dt_s = rp.recommended_dt_s
    every = max(1, round(1.0 / (measurement_rate_hz * dt_s)))
    out = default_out_dir() if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    overrides = [Parameter("estimator", value=True),
                 Parameter("measurement_noise", value=float(noise_std)),
                 Parameter("capacitance_noise_rel", value=float(capacitance_noise_rel)),
                 Parameter("diagnostics_period", value=0.25),
                 Parameter("voltage_limit", value=max(5000.0, float(wave.max_abs_V)))]
    if estimate_params:
        overrides.append(Parameter("estimate_params", value=list(estimate_params)))
    if preset:
        overrides.append(Parameter("preset", value=preset))
    if params_file:
        overrides.append(Parameter("params_file", value=str(params_file)))
    import sys
    sys.setswitchinterval(2e-4)
    signals = SignalStop()
    stop = signals.event
    feed_stop = threading.Event()
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    tap = _Tap()
    twin = driver = client = executor = spin = feeder = None
    truth: dict = {}
    try:
        twin = DeaTwinNode(namespace=namespace, sinks=[tap.sink], parameter_overrides=overrides)
        with kernel_notice(bank=False, print_fn=print_fn, prog="dea-twin demo --observe",
                           observer=True):
            twin.trigger_configure()
        if twin.engine is None:
            raise ValueError(f"the twin could not be configured: {twin.config_error}")
        dt_ns = twin.engine.dt_ns
        client = Node("dea_observe_client", namespace=namespace)
        col = _Client(client, namespace)
        driver = WaveformDriver(wave, rate_hz=drive_rate_hz, namespace=namespace)
        executor, spin = spin_demo_graph(stop, (twin, client), "dea_observe-spin")
        twin.trigger_activate()
        epoch_ns = twin.engine.epoch_ns
        drift_step = int(round(drift_at_s / (dt_ns * 1e-9)))
        end_step = int(round(duration_s / (dt_ns * 1e-9)))
        plant = LivePlant(twin.resolved.params, dt_ns * 1e-9, measure_every=every,
                          noise_std=noise_std, seed=seed, drift=[(drift_step, drift)])
        drift_label = ", ".join(f"{k} → {v:g}" for k, v in drift.items())
        cap_feed, sensed = None, f"the stretch measured at {1 / (every * dt_ns * 1e-9):g} Hz, " \
                                 f"σ = {noise_std:g}"
        if self_sensing:
            from ..electrical import capacitance as cap_of
            from ..model import pack
            P = pack(twin.resolved.params)
            c0 = float(cap_of(float(twin.resolved.params.lambda0), P))
            cap_feed = (P, capacitance_noise_rel * c0, np.random.default_rng([seed, 1]))
            sensed = (f"self-sensing: the capacitance measured at {1 / (every * dt_ns * 1e-9):g} "
                      f"Hz, σ = {capacitance_noise_rel * c0:.3g} F ({100 * capacitance_noise_rel:g} "
                      f"% of C at rest)")
        print_fn(f"dea-twin demo --observe: plant = the twin's parameters with a hidden drift "
                 f"({drift_label}) at t = {drift_at_s:g} s; {spec} on voltage_cmd; {sensed}, for "
                 f"{duration_s:g} s; writing to {out}", flush=True)
        feeder = threading.Thread(target=_feed, name="dea_observe-plant", args=(
            plant, tap, col.pub, epoch_ns, dt_ns, end_step, feed_stop, truth,
            int(round(_LAG_S / (dt_ns * 1e-9))), cap_feed))
        feeder.start()
        with LiveStatus(twin.engine, duration_s):
            res = driver.run(duration_s + 0.2, stop, match_timeout_s=10.0)
        interrupted = stop.is_set()
        if interrupted:
            say_interrupted(print_fn, res.duration_s, duration_s)
        if not res.matched and not interrupted:
            raise RuntimeError("the twin's voltage_cmd subscription was not matched within 10 s")
        feeder.join(5.0)
        if not _wait_estimator_done(twin, col, len(truth), stop):
            if not stop.is_set():
                print_fn("dea-twin demo --observe: warning: the estimator or the client had not "
                         "caught up within 30 s; the figures cover what arrived", flush=True)
        health = twin._estimator.sink.health(None)
    finally:
        feed_stop.set()
        if feeder is not None:
            feeder.join(2.0)
        close_demo_graph(stop, twin, executor, spin, (driver, client), signals)

    # --- figures ---------------------------------------------------------------------
    drift_stamp = epoch_ns + drift_step * dt_ns
    n = min(len(col.est), len(col.cov))
    est, cov = col.est[:n], col.cov[:n]
    fig = analyse(est, cov, truth, tap.states, estimate_params=cfg.estimate_params,
                  drift_stamp_ns=drift_stamp, epoch_ns=epoch_ns)
    h = health[0] if health else {}
    since = h.get("mismatch_since_ns")
    err_since = h.get("mismatch_error_since_ns")
    # the first non-OK status seen in /diagnostics, and its start time
    first_on = next((d for d in col.diag if d[1] in (1, 2) and "mismatch" in d[2]), None)
    on_s = None
    if first_on is not None:
        try:
            on_s = float(first_on[3].get("mismatch_since_s", "nan"))
        except ValueError:
            on_s = None
    error_on = next((d for d in col.diag if d[1] == 2 and "mismatch" in d[2]), None)
    err_s = None
    if error_on is not None:
        try:
            err_s = float(error_on[3].get("mismatch_error_since_s", "nan"))
        except ValueError:
            err_s = None
    mismatch = {"drift_at_s": drift_at_s, "first_non_ok_since_s": on_s,
                "first_error_since_s": err_s,
                "detection_delay_s": (on_s - drift_at_s) if on_s is not None else None,
                "error_delay_s": (err_s - drift_at_s) if err_s is not None else None,
                "false_alarm_before_drift": bool(on_s is not None and on_s < drift_at_s),
                "final": h.get("mismatch"), "final_since_s":
                    (since - epoch_ns) * 1e-9 if since is not None else None,
                "final_error_since_s":
                    (err_since - epoch_ns) * 1e-9 if err_since is not None else None}
    counts = h.get("counts", {})
    inn = np.array(col.inn).reshape(-1, 3)
    W = cfg.nis_window
    means, levels = _nis_status(inn[:, 2], W, cfg.warn_alpha, cfg.error_alpha, cfg.gate_nis)
    # the innovation rows come in arrival order, one per measurement sent: their stamps
    stamps = sorted(truth)
    inn_t = np.array([(s - epoch_ns) * 1e-9 for s in stamps[:len(inn)]])
    if inn_t.size < len(inn):   # fewer stamps known than rows (never expected): index them
        inn = inn[:inn_t.size]
        means, levels = means[:inn_t.size], levels[:inn_t.size]
    bounds = (*nis_bounds(W, cfg.warn_alpha), nis_bounds(W, cfg.error_alpha)[1])
    # /diagnostics samples the status once a period: it misses a short episode, and on a
    # slow machine the estimator can catch up on one within a pass (20 ms) between two
    # samples. The innovation rows hold every NIS, so the live rule over them gives what
    # was missed.
    on = np.flatnonzero(levels > 0)
    err = np.flatnonzero(levels == 2)
    mismatch["seen_in_diagnostics"] = mismatch["first_non_ok_since_s"] is not None
    if mismatch["first_non_ok_since_s"] is None and on.size:
        on_s = float(inn_t[on[0]])
        mismatch.update(first_non_ok_since_s=on_s, detection_delay_s=on_s - drift_at_s,
                        false_alarm_before_drift=bool(on_s < drift_at_s))
    if mismatch["first_error_since_s"] is None and err.size:
        err_s = float(inn_t[err[0]])
        mismatch.update(first_error_since_s=err_s, error_delay_s=err_s - drift_at_s)
    # back to OK (the window mean under the WARN bound again): from the innovation rows
    back = np.flatnonzero((levels == 0) & (np.arange(levels.size) > on[0])) if on.size else on
    mismatch["ok_again_s"] = float(inn_t[back[0]]) if back.size else None
    rrd = out / "observe.rrd"
    try:
        _write_rrd(rrd, est=est, cov=cov, truth=truth, state=tap.states, inn_t=inn_t,
                   nis_mean=means, levels=levels, bounds=bounds,
                   estimate_params=cfg.estimate_params, epoch_ns=epoch_ns, drift_s=drift_at_s,
                   drift_label=drift_label)
        rrd_note = f"Rerun views: {rrd}  (open with: rerun {rrd})"
    except Exception as exc:  # the views are a convenience: never lose the run over them
        rrd_note = f"Rerun views not written: {exc}"
    m = 8 + len(cfg.estimate_params)
    with open(out / "estimate.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        names = [csv_name(j, "position") for j in JOINT_NAMES] + list(cfg.estimate_params)
        w.writerow(["stamp_ns", TIME_COLUMN, *(f"true_{c}" for c in names[:4]),
                    *(f"est_{c}" for c in names), *(f"std_{c}" for c in names)])
        for (stamp, _, pos), c in zip(est, cov):
            y = truth.get(stamp)
            sd = np.sqrt(np.maximum(np.diag(c.reshape(m, m)), 0.0)) if c.size == m * m else None
            if y is None or sd is None:
                continue
            yy = y[0]
            w.writerow([stamp, step_time_text(stamp - epoch_ns, 1),
                        *(repr(float(v)) for v in positions_of(yy)),
                        *(repr(float(v)) for v in [*pos[:4], *pos[4:4 + len(cfg.estimate_params)]]),
                        *(repr(float(v)) for v in [*sd[:4], *sd[8:]])])
    summary = {"duration_s": duration_s, "waveform": spec, "dt_s": dt_ns * 1e-9,
               "epoch_ns": int(epoch_ns), "measurement_rate_hz": 1 / (every * dt_ns * 1e-9),
               "measurement_noise": noise_std, "drift": drift, "drift_at_s": drift_at_s,
               "measured": "capacitance" if self_sensing else "stretch",
               "capacitance_noise_rel": capacitance_noise_rel if self_sensing else None,
               "estimate_params": list(cfg.estimate_params), "measurements_sent": len(truth),
               "innovation_rows": int(len(inn)), "estimates_received": len(col.est),
               "counts": counts, "events": h.get("events", {}), "figures": fig,
               "mismatch": mismatch, "interrupted": interrupted,
               "outputs": relative_outputs({"estimate": out / "estimate.csv",
                                            "summary": out / "summary.json",
                                            "rerun": rrd if rrd.exists() else None}, out)}
    with open(out / "summary.json", "w") as fh:
        json.dump(_clean(summary), fh, indent=2)
    p = print_fn
    p(f"sent {len(truth)} measurements; the observer took {counts.get('accepted', 0)} "
      f"(refused: {sum(v for k, v in counts.items() if k not in ('accepted', 'recovered'))}); "
      f"received {len(col.est)} estimates")
    for label in ("before_drift", "after_drift"):
        d = fig.get(label)
        if not d:
            continue
        wi = d["within_2sigma"]
        ol = d.get("open_loop_lambda_rms_error")
        p(f"{label.replace('_', ' ')}: λ rms error {d['lambda_rms_error']:.2e} (σ ≈ "
          f"{d['lambda_mean_sigma']:.1e}; open-loop twin {ol:.2e})" if ol is not None else
          f"{label.replace('_', ' ')}: λ rms error {d['lambda_rms_error']:.2e}")
        p(f"  within ±2σ: λ {100 * wi['lambda']:.0f} %, ξ1 {100 * wi['xi_1']:.0f} %, "
          f"ξ2 {100 * wi['xi_2']:.0f} %, ξ3 {100 * wi['xi_3']:.0f} %")
        for name in cfg.estimate_params:
            q = d[name]
            p(f"  {name}: {q['final']:.4f} ± {q['final_sigma']:.4f} (plant {q['truth']:.4f}; "
              f"within ±2σ {100 * q['within_2sigma']:.0f} %)")
    if on_s is not None:
        p(f"mismatch: left OK at t = {on_s:.3f} s ({on_s - drift_at_s:+.3f} s from the drift at "
          f"{drift_at_s:g} s)" + (f", ERROR from t = {err_s:.3f} s" if err_s is not None else "")
          + (f", OK again from t = {mismatch['ok_again_s']:.3f} s" if mismatch["ok_again_s"]
             is not None else "") + f"; now {mismatch['final']}")
    else:
        p(f"mismatch: stayed OK (final {mismatch['final']})")
    p(rrd_note)
    p(f"output: {out}")
    return 130 if interrupted else 0
