"""What the machine takes from a busy thread: the gaps in a busy loop pinned to each CPU.

A real-time figure such as a bank node's lag p99 ≤ 1 ms at 500 Hz (5 late states a second
allowed) can only hold where the CPU that runs the integration thread is not taken away
for longer than that more often than a few times a second. This measures it without the
twin: one process per usable CPU, each pinned to its CPU, reads the clock in a loop for
``--seconds``; every step between two reads longer than 20 µs is a gap in which the loop
did not run (an interrupt, another thread, or, on a virtual machine, the host running
something else on that virtual CPU). Printed per CPU: gaps a second longer than each of
20 µs, 50 µs, 0.1, 0.5, 1, 2 and 5 ms, the share of the time lost and the longest gap, and
with ``--rounds`` > 1 the spread over the rounds.

Then what a sleep costs the code after it: three small bodies (an empty Python call, a
100-iteration Python loop, ``np.array`` of four integers), each timed right after a sleep of
0, 0.5, 2 and 5 ms, p50 and p90 of 300 calls and the p50's ratio to no sleep. A thread that
sleeps between wake-ups, as the node's integration thread does, finds its caches as the
machine left them: on a shared host another tenant may have used them meanwhile.

    python bench/bench_host_noise.py [--seconds 10] [--rounds 1] [--fifo]

By default the loops run at the normal policy (no root needed), all CPUs at once, so run it
on an otherwise idle machine: another busy process shows up as gaps. ``--fifo`` runs each
loop at ``SCHED_FIFO`` priority 1, as the node's integration thread runs where it may (no
normal thread of the machine takes the CPU from it then), one CPU at a time so that the
machine's own threads keep a CPU: what is left are interrupts and the host. Prints figures;
asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

EDGES_MS = (0.02, 0.05, 0.1, 0.5, 1.0, 2.0, 5.0)
FLOOR_NS = 20_000
PAUSES_S = (0.0, 5e-4, 2e-3, 5e-3)
CALLS = 300


def _nothing() -> None:
    pass


def _loop100() -> None:
    s = 0
    for i in range(100):
        s += i


def _small_array() -> None:
    np.array([0, 300, 600, 900])


BODIES = {"empty call": _nothing, "100-step loop": _loop100, "np.array(4)": _small_array}


def after_sleep(body, pause_s: float) -> np.ndarray:
    """µs of `body` right after a sleep of `pause_s`, `CALLS` times."""
    clock = time.perf_counter_ns
    out = np.empty(CALLS)
    for i in range(CALLS):
        time.sleep(pause_s)
        t0 = clock()
        body()
        out[i] = (clock() - t0) * 1e-3
    return out


def child(cpu: int, seconds: float, fifo: bool) -> None:
    """The loop on one CPU; prints the gaps' summary as JSON."""
    os.sched_setaffinity(0, {cpu})
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except PermissionError:
            print(json.dumps({"error": "SCHED_FIFO refused: --fifo needs root or CAP_SYS_NICE"}))
            return
    clock = time.perf_counter_ns
    gaps = []
    prev = clock()
    t_end = prev + int(seconds * 1e9)
    while prev < t_end:
        now = clock()
        if now - prev > FLOOR_NS:
            gaps.append(now - prev)
        prev = now
    g = np.array(gaps, dtype=np.float64) * 1e-6
    print(json.dumps({"per_s": [float((g > e).sum() / seconds) for e in EDGES_MS],
                      "lost": float(g.sum() * 1e-3 / seconds),
                      "max_ms": float(g.max()) if g.size else 0.0}), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="span of each loop")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--fifo", action="store_true",
                    help="loops at SCHED_FIFO 1, one CPU at a time (root or CAP_SYS_NICE)")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child is not None:
        child(a.child, a.seconds, a.fifo)
        return 0
    cpus = sorted(os.sched_getaffinity(0))
    rows = {cpu: [] for cpu in cpus}
    load = os.getloadavg()[0]
    for _ in range(a.rounds):
        # all CPUs at once, or (SCHED_FIFO) one after the other
        groups = [[cpu] for cpu in cpus] if a.fifo else [cpus]
        for group in groups:
            procs = {cpu: subprocess.Popen(
                [sys.executable, __file__, "--child", str(cpu), "--seconds", str(a.seconds)]
                + (["--fifo"] if a.fifo else []), stdout=subprocess.PIPE, text=True)
                for cpu in group}
            for cpu, p in procs.items():
                r = json.loads(p.communicate()[0])
                if "error" in r:
                    print(f"bench_host_noise: {r['error']}", file=sys.stderr)
                    return 2
                rows[cpu].append(r)
    print(f"busy loops pinned to CPUs {cpus}"
          + (", SCHED_FIFO 1, one CPU at a time" if a.fifo else ", normal policy, all at once")
          + f", {a.seconds:g} s, {a.rounds} round(s), load {load:.2f} before; gaps a second "
          "longer than each threshold" + (" (min-max over the rounds)" if a.rounds > 1 else ""))
    head = "".join(f" {('>' + format(e * 1e3, 'g') + ' µs') if e < 1 else ('>' + format(e, 'g') + ' ms'):>10}"
                   for e in EDGES_MS)
    print(f"{'CPU':>4}{head} {'lost':>12} {'longest':>14}")

    def span(xs, fmt):
        lo, hi = min(xs), max(xs)
        return f"{lo:{fmt}}" if lo == hi else f"{lo:{fmt}}-{hi:{fmt}}"

    for cpu, rs in rows.items():
        cells = "".join(f" {span([r['per_s'][i] for r in rs], '.0f'):>10}"
                        for i in range(len(EDGES_MS)))
        lost = span([r["lost"] * 100 for r in rs], ".1f") + " %"
        longest = span([r["max_ms"] for r in rs], ".2f") + " ms"
        print(f"{cpu:>4}{cells} {lost:>12} {longest:>14}")
    print("after a sleep, µs p50/p90 (p50 over no sleep's):")
    for name, body in BODIES.items():
        after_sleep(body, 0.0)
        cells = []
        for pause in PAUSES_S:
            t = np.percentile(after_sleep(body, pause), [50, 90])
            if not pause:
                base = t[0]
            cells.append(f"{pause * 1e3:g} ms {t[0]:.2f}/{t[1]:.2f}"
                         + (f" ({t[0] / base:.0f}x)" if pause else ""))
        print(f"  {name:14} " + ", ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
