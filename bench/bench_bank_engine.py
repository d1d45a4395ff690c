"""A bank's integration thread without ROS: the lag of its states, every voltage changed at 100 Hz.

``bench/bench_bank_node.py`` measures the whole node; this measures what is left of it when
ROS is taken away, to tell the engine's share of the lag from the rest. One
:class:`~dea_twin.runtime.engine.Engine` in real time over a
:class:`~dea_twin.bank.BankIntegrator` of N vhb4910 actuators (dt 1e-4 s), its kernels and
message loop compiled before the clock as the node does (``dea_twin.jitcache``). Each state
is CDR-encoded as the node encodes it (``state``, ``joint_states`` and the other output
topics, then dropped), and one thread hands every actuator a new voltage at ``--change-hz`` through
``Engine.submit_many``, as the node's executor does (1500 or 2500 V, alternating along the bank
and in time: a 1 kV jump for every actuator, the commands of ``bench/bench_bank_node.py``). No
executor, no middleware, no recording, no subscriber. The lag per published state is the
engine's own figure (the one the node's ``/diagnostics`` report).

Where the commands fall against the publish boundaries decides how much of the work refined
after each jump a boundary finds (``msgs_doc/node.md``, *A bank in real time*): ``--offsets``
takes the commands at fixed times after a boundary (ms), ``free`` leaves the command thread
on its own clock. Each run is a process of its own.

``--helpers D`` adds two runs per configuration, each beside a load that is busy a share D
of the time in 100 µs pieces (the commands on their own clock): ``gil``, a thread in the
engine's process running Python (it holds the GIL the integration thread needs, as the
node's executor, recorder and sinks do), and ``cpu``, the same loop in a process of its own
(it takes CPU time, no GIL). The node's helper threads hold the GIL about a quarter of the
time (``msgs_doc/node.md``): ``--helpers 0.25``.

    python bench/bench_bank_engine.py [--configs 300@500,1000@50] [--seconds 8]
                                      [--offsets free,0.5,1.0,1.5] [--change-hz 100]
                                      [--helpers 0.25]

Printed per run: the lag p50, p99 and maximum, the process's CPU (a ``gil`` helper's
included) and the integration thread's scheduling at the end (it takes SCHED_FIFO where the
process may, as in the node). Run it on an otherwise idle machine. Prints figures; asserts
nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

DT_NS = 100_000
SETTLE_S = 1.5
PIECE_S = 100e-6     # a helper's busy piece


def busy(duty: float, stop: threading.Event | None = None) -> None:
    """Run Python for `PIECE_S` at a time, sleeping between, busy a share `duty` of the time
    (until `stop` is set; forever without it)."""
    rest = PIECE_S * (1.0 - duty) / duty
    clock = time.perf_counter
    while stop is None or not stop.is_set():
        t_end = clock() + PIECE_S
        while clock() < t_end:
            pass
        time.sleep(rest)


def child(n: int, rate_hz: float, seconds: float, offset_ms: float | None,
          change_hz: float, helper: str = "", duty: float = 0.0) -> dict:
    """One run: the engine's lag figures over `seconds` after a settling span, beside a
    `helper` load (``gil`` or ``cpu``, busy a share `duty`) where one is named."""
    from dea_twin.bank import BankIntegrator
    from dea_twin.config import resolve
    from dea_twin.jitcache import warm_up
    from dea_twin.runtime.engine import Engine
    from dea_twin.runtime.layout import joint_names
    from dea_twin.runtime.policy import publish_stride
    from dea_twin.runtime.state_cdr import StateEncoders, state_frames

    sys.setswitchinterval(5e-4)          # as dea_twin.node.process sets it
    p = resolve("vhb4910").params
    integ = BankIntegrator([p] * n, DT_NS * 1e-9)
    # compile (or load) what the first step and state need before the clock, as the node does
    warm_up(integ, prog="bench_bank_engine", print_fn=lambda *a, **k: None)
    names = [f"a{i}" for i in range(n)]
    enc = StateEncoders(joint_names(names), names, "", names)

    def encode(s) -> None:   # every message of the state, as the node encodes them
        state_frames(enc, s)

    stride = publish_stride(rate_hz, DT_NS)
    eng = Engine(integ, dt_ns=DT_NS, publish_stride=stride, epoch_ns=0, on_publish=encode)
    stop = threading.Event()
    alt = np.arange(n)

    def commands() -> None:
        period = 1.0 / change_hz
        nxt = time.monotonic()
        if offset_ms is not None:   # the 20th boundary after step 0, plus the offset
            nxt = eng._mono_of_step(20 * stride) * 1e-9 + offset_ms * 1e-3
        j = 0
        while not stop.is_set():
            stop.wait(max(0.0, nxt - time.monotonic()))
            eng.submit_many(1500.0 + 1000.0 * ((alt + j) % 2), time.monotonic_ns())
            j += 1
            nxt += period

    load = None
    if helper == "gil":
        threading.Thread(target=busy, args=(duty, stop), daemon=True).start()
    elif helper == "cpu":
        load = subprocess.Popen([sys.executable, __file__, "--busy", str(duty)])
    eng.start()
    th = threading.Thread(target=commands, daemon=True)
    th.start()
    time.sleep(SETTLE_S)
    eng.stats(new_period=True)
    c0, w0 = time.process_time(), time.monotonic()
    time.sleep(seconds)
    st = eng.stats(new_period=True)
    cpu = (time.process_time() - c0) / (time.monotonic() - w0)
    stop.set()
    eng.stop()
    th.join()
    if load is not None:
        load.kill()
        load.wait()
    return {"p50": st.lag_p50_ms, "p99": st.lag_p99_ms, "max": st.lag_max_ms, "cpu": cpu,
            "priority": eng.priority}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="300@500,1000@50", help="N@rate_hz, comma-separated")
    ap.add_argument("--seconds", type=float, default=8.0, help="measured span per run")
    ap.add_argument("--offsets", default="free,0.5,1.0,1.5",
                    help="command times after a publish boundary (ms), or free; comma-separated")
    ap.add_argument("--change-hz", type=float, default=100.0,
                    help="new voltage for every actuator this often")
    ap.add_argument("--helpers", type=float, default=0.0,
                    help="also run beside a GIL-holding thread and a busy process, each busy "
                         "this share of the time (0 < D < 1)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--busy", type=float, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.busy is not None:
        busy(a.busy)
        return 0
    if a.child:
        n, rate, off, helper = a.child.split(":")
        print(json.dumps(child(int(n), float(rate), a.seconds,
                               None if off == "free" else float(off), a.change_hz, helper,
                               a.helpers)), flush=True)
        return 0
    if a.helpers and not 0.0 < a.helpers < 1.0:
        print(f"bench_bank_engine: --helpers wants a share between 0 and 1, got {a.helpers:g}",
              file=sys.stderr)
        return 2
    try:
        configs = [(int(c.split("@")[0]), float(c.split("@")[1])) for c in a.configs.split(",")]
        offsets = [o if o == "free" else f"{float(o):g}" for o in a.offsets.split(",")]
    except (ValueError, IndexError):
        print(f"bench_bank_engine: --configs wants N@rate_hz,... and --offsets ms or free, "
              f"got {a.configs!r} and {a.offsets!r}", file=sys.stderr)
        return 2
    print(f"the engine alone (no ROS), dt {DT_NS * 1e-9:g} s, every voltage changed at "
          f"{a.change_hz:g} Hz, {a.seconds:g} s per run, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.2f}")
    print(f"{'config':>9} {'commands, load':>24} {'lag p50':>9} {'lag p99':>9} {'lag max':>9} "
          f"{'CPU':>5}  integration thread")
    runs = [(off, "") for off in offsets]
    if a.helpers:
        runs += [("free", "gil"), ("free", "cpu")]
    for n, rate in configs:
        for off, helper in runs:
            r = subprocess.run([sys.executable, __file__, "--child", f"{n}:{rate:g}:{off}:{helper}",
                                "--seconds", str(a.seconds), "--change-hz", str(a.change_hz),
                                "--helpers", str(a.helpers)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                last = (r.stderr.strip().splitlines() or ["no output"])[-1]
                print(f"bench_bank_engine: the run {n}@{rate:g} failed: {last}", file=sys.stderr)
                return 1
            f = json.loads(r.stdout.strip().splitlines()[-1])
            where = "own clock" if off == "free" else f"{off} ms after"
            if helper:
                where = f"{where}, {helper} {a.helpers:g}"
            print(f"{f'{n}@{rate:g}':>9} {where:>24} {f['p50']:7.2f}ms {f['p99']:7.2f}ms "
                  f"{f['max']:7.2f}ms {f['cpu'] * 100:4.0f}%  {f['priority']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
