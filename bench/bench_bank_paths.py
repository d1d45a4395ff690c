"""What a bank node's threads spend per message beside the integration, against the baseline code.

In a bank node every Python thread beside the integration thread holds the GIL the
integration thread needs (msgs_doc/node.md), so their work per message is part of the lag's
tail, and the integration thread's own work per state is time it does not step. Three paths,
each CPU time per message for N actuators, every actuator's voltage changed:

* ``commands``: the executor's part of ``DeaTwinNode._on_commands``: the message decoded
  as that tree's node does (``bag.cdr.float64_multi_array_values`` where the tree has it,
  else ``rclpy.serialization.deserialize_message``) and judged, counted and queued
  (``runtime.commands.CommandInput.vector``, against an engine that takes every batch);
* ``applied``: the sinks thread's part of the applied-input records of that change: the rows
  laid out and batched (``runtime.sinks.AppliedRows``) and published on a real rclpy publisher
  (``node.outputs.StateOutput.publish_applied``, no subscriber);
* ``state``: the integration thread's part of one published state: ``runtime.engine.Engine._publish``
  of that tree (the state arrays, the electrical topic, the breakdown margins tracked), with its
  states handed to a callback that keeps nothing (the CDR encoding and the publish that follow
  are the same code in the trees measured so far).

The baseline is the code of a git revision (``--baseline``, default ``main``) imported beside
this tree's (``bench/baseline.py``). Per repeat each (path, N, code) cell is timed round robin;
printed are the medians and the ratio new/baseline.

    python bench/bench_bank_paths.py [--sizes 300,1000] [--messages 300] [--repeats 7]
                                     [--baseline REV]

Prints figures; asserts nothing. Figures are CPU time of this thread alone, so another
process on the machine changes them less than it changes wall times.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

import baseline


class _TakesAll:
    """An engine that is running and queues every batch it is given."""

    running = True

    def submit_many(self, values_V, recv_mono_ns, actuators=None) -> bool:
        return True


def _commands_path(pkg, n: int):
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray
    commands = __import__(f"{pkg}.runtime.commands", fromlist=["x"])
    diag = __import__(f"{pkg}.runtime.diagnostics", fromlist=["x"])
    cdr = __import__(f"{pkg}.bag.cdr", fromlist=["x"])
    cmd = commands.CommandInput(diag.BANK_COUNTERS, n, lambda: (5000.0, False), _TakesAll)
    raws = [cdr.encode_float64_multi_array((1500.0 + 1000.0 * ((np.arange(n) + j) % 2)).tolist())
            for j in (0, 1)]
    state = {"j": 0}

    fast = getattr(cdr, "float64_multi_array_values", None)   # the node's reading, if it has it

    def one() -> None:
        raw = raws[state["j"] % 2]
        state["j"] += 1
        values = fast(raw) if fast is not None else None
        if values is None:
            values = np.array(deserialize_message(raw, Float64MultiArray).data, dtype=np.float64)
        cmd.vector(values, time.monotonic_ns())
    return one


def _applied_path(pkg, n: int, node):
    from std_msgs.msg import Float64MultiArray
    sinks = __import__(f"{pkg}.runtime.sinks", fromlist=["x"])
    shape_mod = __import__(f"{pkg}.runtime.shape", fromlist=["x"])
    outputs = __import__(f"{pkg}.node.outputs", fromlist=["x"])
    out = outputs.StateOutput.__new__(outputs.StateOutput)   # only its applied publisher
    out._applied_pub = node.create_publisher(Float64MultiArray, f"applied_{pkg}_{n}", 10)
    shape = shape_mod.Bank([f"a{i}" for i in range(n)])
    rows = sinks.AppliedRows(lambda: shape, out.publish_applied)
    idx = np.arange(n)
    volts = [1500.0 + 1000.0 * ((idx + j) % 2) for j in (0, 1)]
    state = {"k": 0}

    def one() -> None:
        k = state["k"]
        state["k"] += 1
        rows.on_applied_rows(sinks.AppliedInputs(k, idx, volts[k % 2], "command"))
        rows.flush()   # one message's rows go out together (the batch's wall-time limit)
    return one


def _state_path(pkg, n: int):
    config = __import__(f"{pkg}.config", fromlist=["x"])
    bank_mod = __import__(f"{pkg}.bank.integrator", fromlist=["x"])
    engine_mod = __import__(f"{pkg}.runtime.engine", fromlist=["x"])
    sinks = __import__(f"{pkg}.runtime.sinks", fromlist=["x"])
    p = config.resolve("vhb4910").params
    bank = bank_mod.BankIntegrator([p] * n, 1e-4)
    eng = engine_mod.Engine(bank, dt_ns=100_000, publish_stride=20, epoch_ns=0,
                            on_publish=lambda s: None, dispatcher=sinks.SinkDispatcher(),
                            lockstep=True, real_time_factor=0.0)
    u = 1500.0 + 1000.0 * (np.arange(n) % 2)
    eng.u = u
    eng._plant.advance(u, 199)
    eng._keep_prev()   # the step before the state: the electrical current has one
    eng._plant.advance(u, 1)

    def one() -> None:
        eng._publish(fresh=True)
    return one


def _cpu_us(fn, messages: int) -> float:
    t0 = time.thread_time_ns()
    for _ in range(messages):
        fn()
    return (time.thread_time_ns() - t0) / messages / 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="300,1000", help="bank sizes N, comma-separated")
    ap.add_argument("--messages", type=int, default=300, help="messages per timed cell")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--baseline", default="main", help="git revision of the baseline")
    a = ap.parse_args(argv)
    try:
        sizes = [int(x) for x in a.sizes.split(",") if x]
    except ValueError:
        print("bench_bank_paths: error: --sizes takes N,N,...", file=sys.stderr)
        return 2
    import rclpy
    old = baseline.load(a.baseline).__name__
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=200)
    node = rclpy.create_node("bench_bank_paths", context=ctx)
    try:
        cells = {}
        for n in sizes:
            for label, pkg in (("base", old), ("new", "dea_twin")):
                cells[("commands", n, label)] = _commands_path(pkg, n)
                cells[("applied", n, label)] = _applied_path(pkg, n, node)
                cells[("state", n, label)] = _state_path(pkg, n)
        for fn in cells.values():   # warm: first calls, imports, allocations
            _cpu_us(fn, 20)
        times: dict = {key: [] for key in cells}
        for _ in range(a.repeats):
            for key, fn in cells.items():
                times[key].append(_cpu_us(fn, a.messages))
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    print(f"CPU time per commands message (every actuator's voltage changed) or state, median of "
          f"{a.repeats} repeats of {a.messages} messages; baseline {a.baseline}")
    print(f"  {'path':>9s} {'N':>6s} {'base µs':>9s} {'new µs':>9s} {'new/base':>9s}")
    for path in ("commands", "applied", "state"):
        for n in sizes:
            b = statistics.median(times[(path, n, "base")])
            w = statistics.median(times[(path, n, "new")])
            print(f"  {path:>9s} {n:6d} {b:9.1f} {w:9.1f} {w / b:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
