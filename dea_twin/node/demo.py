"""``dea-twin demo``: the twin and a waveform driver in one process, with a client that records.

The twin (:class:`~dea_twin.node.twin_node.DeaTwinNode`) runs in real time from
the rest state; the driver publishes the waveform on ``voltage_cmd`` once the
twin's subscription is matched; a collector node receives ``state``,
``~/applied_input`` and ``/diagnostics`` over ROS like any client. At the end
the demo writes into the output folder

* ``states.csv`` — every received state: ``stamp_ns,step,t,U`` and every output channel
  of :data:`dea_twin.runtime.layout.CHANNELS` by its name (``lambda,dlambda,xi1,...``),
* ``applied_inputs.csv`` — every change of the held voltage (``step,t,U,cause``),
* ``summary.json`` — the run configuration and the figures printed at the end,
* ``run.mcap`` — the rosbag2-compatible recording of the run (always made; replay it
  with ``dea-twin replay``),
* ``run.rrd`` — the Rerun views of that recording (open it with ``rerun run.rrd``),

plus whatever the sinks made by :data:`SINK_FACTORIES` write: a user's own sinks plug in
there (``SINK_FACTORIES.append(lambda ctx: MySink(ctx.out_dir))``; each factory gets a
:class:`DemoContext` and returns a :class:`~dea_twin.runtime.sinks.Sink` or None, and may
register files in ``ctx.outputs``). The recorder is the node's own (its ``record_path``
parameter, one row of :data:`dea_twin.runtime.sinks.OPTIONAL_SINKS`).
"""
from __future__ import annotations

import json
import math
import resource
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..runtime.layout import output_topics
from ..runtime.stop import SignalStop

__all__ = ["run_demo", "DemoContext", "SINK_FACTORIES", "phase_and_amplitude", "default_out_dir",
           "relative_outputs"]


@dataclass
class DemoContext:
    """What a sink factory gets: where to write and what runs."""

    out_dir: Path
    waveform_spec: str
    duration_s: float
    preset: str | None
    params_file: str | None
    namespace: str
    outputs: dict = field(default_factory=dict)   # label -> path, listed in summary.json


#: Factories of extra twin sinks for the demo (bag recorder, Rerun view, ...).
SINK_FACTORIES: list[Callable[[DemoContext], object]] = []


def default_out_dir(base: Path | None = None) -> Path:
    """A new folder ``dea_demo_YYYYmmdd-HHMMSS[-n]`` under `base` (default: the current
    directory, and then the path is relative, as the demo prints it)."""
    base = Path() if base is None else Path(base)
    stem = time.strftime("dea_demo_%Y%m%d-%H%M%S")
    path = base / stem
    n = 1
    while path.exists():
        path = base / f"{stem}-{n}"
        n += 1
    return path


def relative_outputs(outputs: dict, folder) -> dict:
    """`outputs` (label -> path, as given: relative to the current directory or absolute)
    as ``summary.json`` lists them: relative to `folder`, the folder the summary is in
    (None stays None). One rule for every demo, so a moved or copied folder still holds."""
    import os
    return {k: None if v is None else os.path.relpath(os.path.abspath(v), os.path.abspath(folder))
            for k, v in outputs.items()}


def phase_and_amplitude(step: np.ndarray, u: np.ndarray, lam: np.ndarray, dt_s: float,
                        freq_hz: float, start_step: int, end_step: int | None = None) -> dict:
    """Fundamental components of U and λ over whole periods in [`start_step`, `end_step`].

    Each is a least-squares fit of mean + cos + sin at `freq_hz` to the samples. On
    uniform samples over whole periods that is the Fourier component; unlike the
    plain Fourier sum it stays right when states were lost on the way (a best-effort
    topic on a loaded machine), where the sum picks up the mean through the gaps.
    Skips the first period when at least two whole periods are available (the start
    transient). Phase lag = arg Û − arg λ̂ in degrees, in (−180, 180], positive when
    λ lags U.
    """
    period_steps = 1.0 / (freq_hz * dt_s)
    last = step[-1] if step.size else start_step
    if end_step is not None:
        last = min(last, end_step)
    avail = (last - start_step) / period_steps if step.size else 0.0
    n_per = int(math.floor(avail + 1e-9))
    if n_per < 1:
        return {"periods": 0}
    skip = 1 if n_per >= 2 else 0
    a = start_step + skip * period_steps
    b = start_step + n_per * period_steps
    m = (step >= a) & (step < b)
    if m.sum() < 8:
        return {"periods": 0}
    wt = 2 * math.pi * freq_hz * (step[m] * dt_s)
    basis = np.column_stack([np.ones(wt.size), np.cos(wt), np.sin(wt)])
    (_, uc, us), (_, lc, ls) = np.linalg.lstsq(basis, np.column_stack([u[m], lam[m]]),
                                               rcond=None)[0].T
    U, L = complex(uc, -us), complex(lc, -ls)   # x ≈ mean + Re(X·exp(iωt))
    lag = math.degrees(np.angle(U) - np.angle(L))
    lag = (lag + 180.0) % 360.0 - 180.0
    if lag == -180.0:
        lag = 180.0
    return {"periods": n_per - skip, "window_s": [a * dt_s, b * dt_s],
            "u_fundamental_V": float(abs(U)), "lambda_fundamental": float(abs(L)),
            "lambda_pp": float(lam[m].max() - lam[m].min()),
            "lambda_min": float(lam[m].min()), "lambda_max": float(lam[m].max()),
            "phase_lag_deg": float(lag)}


class _Collector:
    def __init__(self, node, ns: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import (DurabilityPolicy, QoSProfile, ReliabilityPolicy,
                               qos_profile_sensor_data)
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        self.rows: list[tuple] = []
        self.applied: list[tuple[int, float, int]] = []
        self.diag: dict = {}            # the newest status per name
        self.diag_msgs = 0               # /diagnostics messages of this twin received
        self.recv_ns: list[int] = []
        self.lock = threading.Lock()
        node.create_subscription(JointState, f"{ns}/state", self._on_state,
                                 QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT))
        node.create_subscription(Float64MultiArray, f"{ns}/dea_twin/applied_input", self._on_applied,
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        # every output topic of the contract (runtime.layout.output_topics), by stamp
        self.outputs: dict[str, dict[int, list]] = {}
        for topic in output_topics():
            self.outputs[topic] = {}
            node.create_subscription(JointState, f"{ns}/{topic}",
                                     lambda m, t=topic: self._on_output(t, m),
                                     QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.twin_fqn = f"{ns}/dea_twin"
        del qos_profile_sensor_data

    def _on_state(self, m) -> None:
        st = m.header.stamp
        self.rows.append((st.sec * 1_000_000_000 + st.nanosec, *m.position, *m.velocity, *m.effort))
        self.recv_ns.append(time.time_ns())

    def _on_output(self, topic: str, m) -> None:
        st = m.header.stamp
        self.outputs[topic][st.sec * 1_000_000_000 + st.nanosec] = list(m.position)

    def outputs_by_stamp(self) -> dict:
        """Topic -> (m, n_channels) values at the stamps of the received states (NaN if none)."""
        stamps = [r[0] for r in self.rows]
        out = {}
        for topic, chans in output_topics().items():
            got = self.outputs.get(topic, {})
            nan = [math.nan] * len(chans)
            out[topic] = np.array([got.get(s, nan) for s in stamps], dtype=float).reshape(-1, len(chans))
        return out

    def _on_applied(self, m) -> None:
        d = list(m.data)
        for i in range(0, len(d) - 2, 3):
            self.applied.append((int(d[i]), d[i + 1], int(d[i + 2])))

    def _on_diag(self, m) -> None:
        mine = [s for s in m.status if s.name.startswith(self.twin_fqn + ":")]
        for s in mine:
            self.diag[s.name.split(": ", 1)[1]] = {kv.key: kv.value for kv in s.values}
        self.diag_msgs += bool(mine)


def _clean(obj):
    # JSON has no NaN/inf: write null
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _num(text, default=math.nan):
    try:
        return float(text)
    except (TypeError, ValueError):
        return default


def _views_from_bag(ctx: DemoContext) -> str:
    """Write the Rerun views of the demo's bag beside it; returns a line for the summary."""
    bag = ctx.outputs.get("bag")
    if not bag or not Path(bag).exists():
        return "Rerun views: no recording to show"
    try:
        from ..viz.bagview import bag_to_rrd
        rrd, _ = bag_to_rrd(bag)
    except Exception as exc:  # the views are a convenience: never lose the run over them
        return f"Rerun views not written: {exc}"
    ctx.outputs["rerun"] = str(rrd)
    return f"Rerun views: {rrd}  (open with: rerun {rrd})"


def kernel_notice(bank: bool, print_fn=print, prog: str = "dea-twin demo",
                  observer: bool = False):
    """The :class:`~dea_twin.jitcache.CompileNotice` of the kernels a twin compiles when it
    is configured: the single twin's, for a bank also the bank kernel's, and with the
    estimator (`observer`) the filter's (its sink warms them when it is configured)."""
    from .. import kernel
    from ..jitcache import COLD_COMPILE_S, CompileNotice, observer_kernels
    # the node's batch call (FixedStepDP5.held_kernel of the Dormand–Prince tableau)
    dispatchers, estimate = [kernel.run_held_ws7], COLD_COMPILE_S["twin"]
    if bank:
        from ..bank import kernel as bank_kernel
        dispatchers.append(bank_kernel.run_bank)
        estimate += COLD_COMPILE_S["bank"]
    if observer:
        dispatchers += observer_kernels()
        estimate += COLD_COMPILE_S["observer"]
    return CompileNotice(prog, dispatchers, estimate, print_fn=print_fn)


class LiveStatus:
    """One status line on a terminal while a demo runs: simulated time, sim/wall, held U.

    Rewritten in place (carriage return) every `period_s` on `stream` (stderr) when it is
    a terminal; nothing at all otherwise, so logs and captured output stay clean.
    """

    def __init__(self, engine, duration_s: float, stream=None, period_s: float = 0.5) -> None:
        import sys

        from ..jitcache import _isatty
        self.engine = engine
        self.duration_s = duration_s
        self.stream = sys.stderr if stream is None else stream
        self.period_s = period_s
        self.enabled = _isatty(self.stream)
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def line(self) -> str:
        st = self.engine.stats(new_period=False)   # the demo's twin starts at step 0
        return (f"  t = {st.t_s:7.2f} s of {self.duration_s:g} s   sim/wall {st.sim_over_wall_run:.5f}"
                f"   U = {st.u_held_V:7.1f} V" + ("   FAULT" if st.fault else ""))

    def _run(self) -> None:
        while not self._done.wait(self.period_s):
            self.stream.write("\r" + self.line() + "\033[K")
            self.stream.flush()

    def __enter__(self) -> "LiveStatus":
        if self.enabled:
            self._thread = threading.Thread(target=self._run, name="dea_demo-status", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()
            self.stream.write("\r\033[K")   # leave the terminal as it was
            self.stream.flush()


def say_interrupted(print_fn, ran_s: float, duration_s: float) -> None:
    """The console line after Ctrl-C (SIGINT/SIGTERM): the files are still written."""
    print_fn(f"dea-twin demo: interrupted after {ran_s:.1f} s of {duration_s:g} s; writing "
             "what ran (summary.json: \"interrupted\": true)", flush=True)


def spin_demo_graph(stop: threading.Event, nodes, name: str):
    """The executor of a demo's nodes and the thread that spins it until `stop` (started)."""
    import rclpy
    from .session import make_executor
    executor = make_executor()
    for n in nodes:
        executor.add_node(n)

    def _spin():
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    spin = threading.Thread(target=_spin, name=name)
    spin.start()
    return executor, spin


def wait_client_caught_up(twin, stop: threading.Event, applied_rows: Callable[[], int],
                          newest_stamp_ns: Callable[[], int | None], print_fn=print,
                          timeout_s: float = 30.0) -> bool:
    """Wait until a demo's in-process client holds what the twin has sent by now.

    That is every row published on ``~/applied_input`` and a state at or past the
    twin's current step. On a loaded machine the client's callbacks run seconds
    behind the twin, and a fixed pause would leave the files and figures without
    the end of the run (or without any applied input). False after `timeout_s` (said
    with `print_fn`) or on `stop`.
    """
    stamp_end = twin.engine.stats(new_period=False).stamp_ns
    t_end = time.monotonic() + timeout_s
    twin.dispatcher.flush(timeout_s)   # the records up to now have reached the sinks
    topic = twin.applied_topic
    while not stop.is_set():
        if (not topic.buf and applied_rows() >= topic.rows_published
                and (newest_stamp_ns() or 0) >= stamp_end):
            return True
        if time.monotonic() > t_end:
            print_fn(f"dea-twin demo: warning: the client had not received every state and "
                     f"applied input within {timeout_s:g} s; the files cover what arrived",
                     flush=True)
            return False
        stop.wait(0.02)
    return False


def close_demo_graph(stop: threading.Event, twin, executor, spin, others, signals) -> None:
    """Stop a demo's graph in order: the spin thread, the twin (its sinks drained), the
    executor, every node, rclpy; then give the signal handlers back (`signals`, a
    :class:`~dea_twin.runtime.stop.SignalStop`)."""
    import rclpy
    stop.set()
    if spin is not None:      # first: the twin's shutdown destroys endpoints it would wait on
        spin.join(2.0)
    if twin is not None:
        twin.shutdown()
    if executor is not None:
        executor.shutdown(timeout_sec=1.0)
    for n in (*others, twin):
        if n is not None:
            n.destroy_node()
    rclpy.try_shutdown()
    signals.restore()


def run_demo(*, duration_s: float = 60.0, waveform_spec: str | None = None,
             out_dir: Path | None = None, preset: str | None = None,
             params_file: str | None = None, drive_rate_hz: float = 500.0,
             namespace: str = "/dea_demo", print_fn=print) -> int:
    """Run the demo; returns 0, or 130 when interrupted (files are still written)."""
    import rclpy
    import rclpy.signals
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ..signals import DEFAULT_WAVEFORM, parse_waveform
    from .driver import WaveformDriver
    from ..runtime.layout import (CAUSES, JOINT_NAMES, held_voltages, write_applied_csv,
                                  write_states_csv)
    from .twin_node import DeaTwinNode

    spec = waveform_spec or DEFAULT_WAVEFORM
    wave = parse_waveform(spec)          # WaveformError (a ValueError) for a bad spec
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"`--duration` must be positive, got {duration_s!r}")
    # refuse a misspelled preset or a bad parameter file before any folder is made
    from ..config import resolve
    resolve(preset, params_file)
    out = default_out_dir() if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out, spec, duration_s, preset, params_file, namespace)
    # the demo always records: through the node's own `record_path`, as any other run does
    bag = out / "run.mcap"
    ctx.outputs["bag"] = str(bag)
    sinks = [s for s in (f(ctx) for f in SINK_FACTORIES) if s is not None]

    overrides = [Parameter("record_path", value=str(bag))]
    if preset:
        overrides.append(Parameter("preset", value=preset))
    if params_file:
        overrides.append(Parameter("params_file", value=str(params_file)))
    overrides.append(Parameter("voltage_limit", value=max(5000.0, float(wave.max_abs_V))))

    # a short GIL switch interval keeps the integration thread's wake-ups punctual
    import sys
    sys.setswitchinterval(2e-4)
    signals = SignalStop()
    stop = signals.event
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.monotonic()
    twin = driver = client = executor = spin = None
    interrupted = False
    try:
        twin = DeaTwinNode(namespace=namespace, sinks=sinks, parameter_overrides=overrides)
        with kernel_notice(bank=False, print_fn=print_fn):
            twin.trigger_configure()
        if twin.engine is None:
            raise ValueError(f"the twin could not be configured: {twin.config_error}")
        client = Node("dea_demo_client", namespace=namespace)
        col = _Collector(client, namespace)
        driver = WaveformDriver(wave, rate_hz=drive_rate_hz, namespace=namespace)
        executor, spin = spin_demo_graph(stop, (twin, client), "dea_demo-spin")
        twin.trigger_activate()
        print_fn(f"dea-twin demo: {spec} for {duration_s:g} s on preset "
                 f"{twin.resolved.preset or 'custom'} (dt = {twin.engine.dt_ns * 1e-9:g} s), "
                 f"writing to {out}", flush=True)
        with LiveStatus(twin.engine, duration_s):
            res = driver.run(duration_s, stop, match_timeout_s=10.0)
        interrupted = stop.is_set()
        drive_s = res.duration_s
        if interrupted:
            say_interrupted(print_fn, drive_s, duration_s)
        if not res.matched and not interrupted:
            raise RuntimeError("the twin's voltage_cmd subscription was not matched within 10 s")
        wait_client_caught_up(twin, stop, lambda: len(col.applied),
                              lambda: col.rows[-1][0] if col.rows else None, print_fn)
        # let a diagnostics message arrive (one period and a fifth at most)
        t_end = time.monotonic() + 1.2 * twin.get_parameter("diagnostics_period").value
        n_diag = col.diag_msgs
        while col.diag_msgs == n_diag and time.monotonic() < t_end and not stop.is_set():
            time.sleep(0.05)
        eng_stats = twin.engine.stats(new_period=False)
        epoch_ns, dt_ns = twin.engine.epoch_ns, twin.engine.dt_ns
    finally:
        close_demo_graph(stop, twin, executor, spin, (driver, client), signals)
    wall = time.monotonic() - wall0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_pct = 100.0 * ((cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)) / wall

    # --- write what was received ---------------------------------------------------
    nj = len(JOINT_NAMES)
    rows = (np.array(col.rows, dtype=np.float64).reshape(-1, 1 + 3 * nj) if col.rows
            else np.zeros((0, 1 + 3 * nj)))
    stamps = np.array([r[0] for r in col.rows], dtype=np.int64)
    steps = (stamps - epoch_ns) // dt_ns
    # by step, in arrival order within a step: of several rows at one step the last one holds
    applied = sorted(col.applied, key=lambda a: a[0])
    u_at = held_voltages([a[0] for a in applied], [a[1] for a in applied], steps)
    write_states_csv(out / "states.csv", stamps, steps, dt_ns, u_at, rows[:, 1:],
                     col.outputs_by_stamp())
    write_applied_csv(out / "applied_inputs.csv", applied, dt_ns)

    # --- figures ---------------------------------------------------------------------------
    cmd_steps = [a[0] for a in applied if a[2] == CAUSES["command"]]
    analysis: dict = {"periods": 0}
    freq = wave.values.get("freq") if wave.kind in ("sine", "square", "triangle") else None
    if freq and cmd_steps and len(steps) > 8:
        # only the driven span: after the driver stops, the last value is held
        end = cmd_steps[0] + int(round(drive_s / (dt_ns * 1e-9)))
        analysis = phase_and_amplitude(steps, u_at, rows[:, 1], dt_ns * 1e-9, float(freq),
                                       cmd_steps[0], end)
    di = col.diag.get("integrator", {})
    span_s = (stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else math.nan
    expected = (steps[-1] - steps[0]) // max(1, int(di.get("publish_stride", 1) or 1)) + 1 \
        if len(steps) > 1 else 0
    rt = {
        "sim_over_wall": eng_stats.sim_over_wall_run,
        "lag_p50_ms": eng_stats.lag_p50_run_ms, "lag_p99_ms": eng_stats.lag_p99_run_ms,
        "lag_max_ms": eng_stats.lag_max_run_ms, "step_overruns": eng_stats.step_overruns,
        "states_received": int(len(steps)), "states_expected": int(expected),
        "publish_rate_received_hz": (len(steps) - 1) / span_s if span_s and span_s > 0 else math.nan,
        "cpu_percent_process": cpu_pct, "wall_s": wall,
        "diagnostics_sim_over_wall": _num(di.get("sim_over_wall_run")),
    }
    lam = rows[:, 1] if len(steps) else np.zeros(0)
    rrd_note = _views_from_bag(ctx)
    summary = {
        "waveform": spec, "duration_s": duration_s, "preset": twin.resolved.preset if twin else preset,
        "params_file": params_file, "dt_s": dt_ns * 1e-9, "epoch_ns": int(epoch_ns),
        "namespace": namespace, "interrupted": interrupted,
        "fault": eng_stats.fault,
        "lambda_range": [float(lam.min()), float(lam.max())] if lam.size else None,
        "analysis": analysis, "real_time": rt,
        "outputs": relative_outputs({"states": out / "states.csv",
                                     "applied_inputs": out / "applied_inputs.csv",
                                     "summary": out / "summary.json", **ctx.outputs}, out),
    }
    with open(out / "summary.json", "w") as fh:
        json.dump(_clean(summary), fh, indent=2)
    p = print_fn
    p(f"received {rt['states_received']} states ({rt['publish_rate_received_hz']:.1f} Hz), "
      f"{len(applied)} input changes")
    if analysis.get("periods"):
        p(f"stretch over {analysis['periods']} whole period(s) from t = {analysis['window_s'][0]:.3g} s: "
          f"lambda {analysis['lambda_min']:.5f}..{analysis['lambda_max']:.5f} "
          f"(p-p {analysis['lambda_pp']:.5f}, fundamental amplitude {analysis['lambda_fundamental']:.5f}); "
          f"phase lag of lambda behind U {analysis['phase_lag_deg']:.2f} deg")
    elif lam.size:
        p(f"lambda range {lam.min():.5f}..{lam.max():.5f} (no whole period to analyse)")
    p(f"real time: sim/wall {rt['sim_over_wall']:.5f}, lag p50 {rt['lag_p50_ms']:.3f} ms, "
      f"p99 {rt['lag_p99_ms']:.3f} ms, max {rt['lag_max_ms']:.3f} ms, overruns {rt['step_overruns']}, "
      f"CPU {cpu_pct:.0f} % (whole demo process)")
    if summary["fault"]:
        p(f"the twin faulted: {summary['fault']}")
    if "bag" in ctx.outputs:
        p(f"recording: {ctx.outputs['bag']}  (dea-twin replay {ctx.outputs['bag']})")
    p(rrd_note)
    p(f"output: {out}")
    return 130 if interrupted else 0
