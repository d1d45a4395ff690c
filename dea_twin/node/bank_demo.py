"""``dea-twin demo --actuators N``: a bank of N actuators driven by a travelling wave.

The twin runs ``actuators = [a0, …, a(N−1)]`` in one node; the driver publishes one
periodic waveform on ``commands`` with actuator i delayed by i/N of a period (a
wave travelling across the bank); a collecting client receives ``state`` and
``~/applied_input`` over ROS. The output folder gets ``states.csv`` (one row per
state: stamp, step, t, then U and λ of every actuator), ``applied_inputs.csv``
(step, actuator, voltage, cause), ``summary.json`` (per actuator: amplitude and
phase lag of λ over whole periods; the real-time figures), ``run.mcap`` (the node's
recording of the bank: ``dea-twin replay`` re-runs each actuator bit for bit) and
``run.rrd`` (its Rerun views: all stretches, and the first actuator's portraits;
``dea-twin view run.mcap --actuator NAME`` for another).
"""
from __future__ import annotations

import csv
import json
import resource
import time
from pathlib import Path

import numpy as np

from ..runtime.stop import SignalStop

from .demo import (LiveStatus, _clean, close_demo_graph, default_out_dir, kernel_notice,
                   phase_and_amplitude, relative_outputs, say_interrupted, spin_demo_graph,
                   wait_client_caught_up)

__all__ = ["run_bank_demo"]


class _BankCollector:
    def __init__(self, node, ns: str, n: int) -> None:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        self.n = n
        self.stamps: list[int] = []
        self.lam: list[list[float]] = []
        self.applied: list[tuple[int, int, float, int]] = []
        node.create_subscription(JointState, f"{ns}/state", self._on_state,
                                 QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT))
        node.create_subscription(Float64MultiArray, f"{ns}/dea_twin/applied_input", self._on_applied,
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def _on_state(self, m) -> None:
        st = m.header.stamp
        self.stamps.append(st.sec * 1_000_000_000 + st.nanosec)
        self.lam.append(list(m.position[0::4]))

    def _on_applied(self, m) -> None:
        d = list(m.data)
        for i in range(0, len(d) - 3, 4):
            self.applied.append((int(d[i]), int(d[i + 1]), d[i + 2], int(d[i + 3])))


def run_bank_demo(*, n_actuators: int, duration_s: float = 60.0, waveform_spec: str | None = None,
                  out_dir: Path | None = None, preset: str | None = None,
                  params_file: str | None = None, drive_rate_hz: float = 500.0,
                  namespace: str = "/dea_bank", print_fn=print) -> int:
    """Run the bank demo; returns 0, or 130 when interrupted (files are still written)."""
    import rclpy
    import rclpy.signals
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ..config import resolve_bank
    from ..runtime.layout import (INPUT_COLUMN, TIME_COLUMN, channel, held_voltages, step_time_text,
                                  write_applied_csv)
    from ..signals import DEFAULT_WAVEFORM, parse_waveform
    from .driver import WaveformDriver, bank_waveforms
    from .twin_node import DeaTwinNode

    if not (isinstance(n_actuators, int) and 1 <= n_actuators <= 10_000):
        raise ValueError(f"`--actuators` must be a whole number in 1..10000, got {n_actuators!r}")
    names = [f"a{i}" for i in range(n_actuators)]
    spec = waveform_spec or DEFAULT_WAVEFORM
    wave = parse_waveform(spec)
    waves = bank_waveforms([wave], n_actuators, 360.0 / n_actuators)   # needs a periodic wave
    resolve_bank(preset, params_file, names)   # a bad preset or file: refused before any folder
    out = default_out_dir() if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "run.mcap"
    overrides = [Parameter("actuators", value=names), Parameter("record_path", value=str(bag)),
                 Parameter("voltage_limit", value=max(5000.0, float(wave.max_abs_V)))]
    if preset:
        overrides.append(Parameter("preset", value=preset))
    if params_file:
        overrides.append(Parameter("params_file", value=str(params_file)))
    signals = SignalStop()
    stop = signals.event
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.monotonic()
    twin = driver = client = executor = spin = None
    try:
        twin = DeaTwinNode(namespace=namespace, parameter_overrides=overrides)
        with kernel_notice(bank=True, print_fn=print_fn):
            twin.trigger_configure()
        if twin.engine is None:
            raise ValueError(f"the twin could not be configured: {twin.config_error}")
        client = Node("dea_bank_demo_client", namespace=namespace)
        col = _BankCollector(client, namespace, n_actuators)
        driver = WaveformDriver(wave, rate_hz=drive_rate_hz, namespace=namespace, bank=waves)
        executor, spin = spin_demo_graph(stop, (twin, client), "dea_bank_demo-spin")
        twin.trigger_activate()
        dt_ns = twin.engine.dt_ns
        print_fn(f"dea-twin demo: a bank of {n_actuators} actuators, {spec} travelling across "
                 f"them (actuator i {360.0 / n_actuators:g}·i degrees later) on `commands` for "
                 f"{duration_s:g} s (dt = {dt_ns * 1e-9:g} s), writing to {out}", flush=True)
        with LiveStatus(twin.engine, duration_s):
            res = driver.run(duration_s, stop, match_timeout_s=10.0)
        interrupted = stop.is_set()
        if interrupted:
            say_interrupted(print_fn, res.duration_s, duration_s)
        if not res.matched and not interrupted:
            raise RuntimeError("the twin's commands subscription was not matched within 10 s")
        wait_client_caught_up(twin, stop, lambda: len(col.applied),
                              lambda: col.stamps[-1] if col.stamps else None, print_fn)
        st = twin.engine.stats(new_period=False)
        epoch_ns = twin.engine.epoch_ns
    finally:
        close_demo_graph(stop, twin, executor, spin, (driver, client), signals)
    wall = time.monotonic() - wall0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_pct = 100.0 * ((cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)) / wall

    stamps = np.array(col.stamps, dtype=np.int64)
    steps = (stamps - epoch_ns) // dt_ns
    lam = np.array(col.lam, dtype=np.float64).reshape(-1, n_actuators)
    # by step, in arrival order within a step: of several rows at one step the last one holds
    applied = sorted(col.applied, key=lambda a: a[0])
    u_at = np.zeros((steps.size, n_actuators))
    for i in range(n_actuators):
        mine = [(k, v) for k, a, v, _ in applied if a == i]
        u_at[:, i] = held_voltages([r[0] for r in mine], [r[1] for r in mine], steps)
    cols = (INPUT_COLUMN, channel("lambda").name)
    with open(out / "states.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["stamp_ns", "step", TIME_COLUMN, *(f"{n}/{c}" for n in names for c in cols)])
        for j in range(steps.size):
            w.writerow([int(stamps[j]), int(steps[j]), step_time_text(int(steps[j]), dt_ns),
                        *(repr(float(x)) for i in range(n_actuators) for x in (u_at[j, i], lam[j, i]))])
    write_applied_csv(out / "applied_inputs.csv", applied, dt_ns, names)
    freq = wave.values.get("freq")
    first = min((k for k, _, _, c in applied if c == 1), default=None)
    per = {}
    if freq and first is not None and steps.size > 8:
        end = first + int(round(res.duration_s / (dt_ns * 1e-9)))
        for i, n in enumerate(names):
            per[n] = phase_and_amplitude(steps, u_at[:, i], lam[:, i], dt_ns * 1e-9, float(freq),
                                         first, end)
    rt = {"sim_over_wall": st.sim_over_wall_run, "lag_p50_ms": st.lag_p50_run_ms,
          "lag_p99_ms": st.lag_p99_run_ms, "lag_max_ms": st.lag_max_run_ms,
          "step_overruns": st.step_overruns, "states_received": int(steps.size),
          "cpu_percent_process": cpu_pct, "wall_s": wall}
    summary = {"actuators": names, "waveform": spec, "duration_s": duration_s,
               "phase_step_deg": 360.0 / n_actuators, "dt_s": dt_ns * 1e-9,
               "epoch_ns": int(epoch_ns), "namespace": namespace, "analysis": per,
               "real_time": rt, "faults": {n: a.fault for n, a in zip(names, st.actuators) if a.fault},
               "outputs": {"states": out / "states.csv",
                           "applied_inputs": out / "applied_inputs.csv",
                           "summary": out / "summary.json"}}
    rrd_note = "Rerun views: no recording to show"
    if bag.exists():
        summary["outputs"]["bag"] = bag
        try:
            from ..viz.bagview import bag_to_rrd
            rrd, _ = bag_to_rrd(bag, actuator=names[0])
            summary["outputs"]["rerun"] = rrd
            rrd_note = (f"Rerun views: {rrd}  (open with: rerun {rrd}; another actuator: "
                        f"dea-twin view {bag} --actuator {names[-1]})")
        except Exception as exc:  # the views are a convenience: never lose the run over them
            rrd_note = f"Rerun views not written: {exc}"
    summary["outputs"] = relative_outputs(summary["outputs"], out)
    with open(out / "summary.json", "w") as fh:
        json.dump(_clean(summary), fh, indent=2)
    print_fn(f"received {steps.size} states of {n_actuators} actuators, {len(applied)} input changes")
    for n, a in per.items():
        if a.get("periods"):
            print_fn(f"  {n}: lambda p-p {a['lambda_pp']:.5f}, phase lag behind its U "
                     f"{a['phase_lag_deg']:.2f} deg over {a['periods']} period(s)")
    print_fn(f"real time: sim/wall {rt['sim_over_wall']:.5f}, lag p50 {rt['lag_p50_ms']:.3f} ms, "
             f"p99 {rt['lag_p99_ms']:.3f} ms, CPU {cpu_pct:.0f} % (whole demo process)")
    if bag.exists():
        print_fn(f"recording: {bag}  (dea-twin replay {bag}: each actuator bit for bit)")
    print_fn(rrd_note)
    print_fn(f"output: {out}")
    return 130 if interrupted else 0
