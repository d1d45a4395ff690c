"""Both cores for a bank: what its threads get of them, against what the machine gives two processes.

A bank splits its actuators over threads (``BankIntegrator(threads=2)``); how much that gains
depends on the machine as much as on the code. This prints, per input, at N actuators in
batches of ``--batch`` steps (one call per slice, as in the node):

* ``T=1``: one bank on one thread, alone: µs per actuator-step (the reference);
* ``T=2``: the same bank on two threads: its speed-up over ``T=1``;
* ``2 procs``: two processes at once, each stepping its own bank on one thread: their
  aggregate speed-up over ``T=1`` (the scaling this machine gives the kernel with nothing
  shared: no GIL, no handoff, no lane split);

and the handoff a two-thread call pays twice (the worker pool of ``dea_twin.bank.integrator``,
a task that only reads the clock): how long after ``submit`` the worker starts it, and the
round trip until the caller has the result, with no pause between tasks and with a 0.5 ms
sleep before each (the node's integration thread sleeps between its wake-ups).

Inputs as in ``bench/bench_bank.py``: ``const`` (2000 V held), ``stair100`` (every voltage
changed every 100 steps, the steps after each change refined). Every timed run is a child
process (the same code path for all three figures); the two children of ``2 procs`` set
up, report ready, and start timing together. Rounds run the three round robin; printed are
medians over the rounds.

    python bench/bench_bank_cores.py [--n 1000] [--batch 20] [--seconds 3] [--rounds 3]

Run it on an otherwise idle machine (``flock /tmp/dea_cpu.lock`` on a shared one): the
``2 procs`` figure is what a second busy process costs the first. Prints figures; asserts
nothing.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

import numpy as np

INPUTS = ("const", "stair100")


def child(kind: str, n: int, batch: int, threads: int, seconds: float) -> None:
    """One timed run: set up, say ``ready``, wait for a line on stdin, time, print µs per
    actuator-step."""
    import bench_bank as bb
    from dea_twin.bank import BankIntegrator
    from dea_twin.config import load_preset

    base = load_preset("vhb4910").params
    params = [bb.perturbed(base, i) for i in range(n)]
    u = bb.inputs(kind, 4000, n)
    bank = BankIntegrator(params, bb.DT, threads=threads)
    bank.advance_held(u[:bb.SETTLE])
    print("ready", flush=True)
    sys.stdin.readline()
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for lo in range(bb.SETTLE, u.shape[0] - batch + 1, batch):
            bank.advance_held(u[lo:lo + batch])
            steps += batch
    print(f"{(time.perf_counter() - t0) / (steps * n) * 1e6:.6f}", flush=True)


def timed(kind: str, n: int, batch: int, threads: int, seconds: float, copies: int) -> list[float]:
    """µs per actuator-step of `copies` child runs started together."""
    args = [sys.executable, __file__, "--child", kind, "--n", str(n), "--batch", str(batch),
            "--threads", str(threads), "--seconds", str(seconds)]
    procs = [subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for _ in range(copies)]
    for p in procs:
        if p.stdout.readline().strip() != "ready":
            raise SystemExit(f"bench_bank_cores: a child run failed to start ({' '.join(args)})")
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    out = [float(p.communicate()[0].split()[-1]) for p in procs]
    return out


def handoff(pause_s: float, count: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Start latency and round trip (µs) of trivial tasks on the bank's worker pool."""
    from dea_twin.bank.integrator import _pool

    pool = _pool(1)
    pool.submit(time.perf_counter_ns).result()
    start, trip = np.empty(count), np.empty(count)
    for i in range(count):
        if pause_s:
            time.sleep(pause_s)
        t0 = time.perf_counter_ns()
        t1 = pool.submit(time.perf_counter_ns).result()
        t2 = time.perf_counter_ns()
        start[i], trip[i] = (t1 - t0) * 1e-3, (t2 - t0) * 1e-3
    return start, trip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="actuators in the bank")
    ap.add_argument("--batch", type=int, default=20, help="steps per advance_held call")
    ap.add_argument("--seconds", type=float, default=3.0, help="timed span of each run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--child", choices=INPUTS, help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child(a.child, a.n, a.batch, a.threads, a.seconds)
        return 0
    runs = {(kind, v): [] for kind in INPUTS for v in ("T=1", "T=2", "2 procs")}
    for _ in range(a.rounds):
        for kind in INPUTS:
            one = timed(kind, a.n, a.batch, 1, a.seconds, 1)[0]
            two = timed(kind, a.n, a.batch, 2, a.seconds, 1)[0]
            pair = timed(kind, a.n, a.batch, 1, a.seconds, 2)
            runs[kind, "T=1"].append(one)
            runs[kind, "T=2"].append(one / two)
            runs[kind, "2 procs"].append(sum(one / x for x in pair))
    med = statistics.median
    print(f"N = {a.n}, batches of {a.batch} steps, {a.seconds:g} s per run, medians of "
          f"{a.rounds} rounds (min-max in brackets)")
    print(f"{'input':9} {'T=1 µs/act-step':>16} {'T=2 speed-up':>18} {'2 procs speed-up':>20}")

    def cell(x, fmt):
        return f"{med(x):{fmt}} [{min(x):{fmt}}-{max(x):{fmt}}]"

    for kind in INPUTS:
        print(f"{kind:9} {cell(runs[kind, 'T=1'], '.4f'):>16} {cell(runs[kind, 'T=2'], '.2f'):>18} "
              f"{cell(runs[kind, '2 procs'], '.2f'):>20}")
    for pause in (0.0, 5e-4):
        start, trip = handoff(pause)
        p = lambda x: "/".join(f"{v:.0f}" for v in np.percentile(x, [50, 99]))  # noqa: E731
        print(f"worker pool handoff, {'no pause' if not pause else '0.5 ms sleep before each'}: "
              f"start after submit p50/p99 {p(start)} µs, round trip {p(trip)} µs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
