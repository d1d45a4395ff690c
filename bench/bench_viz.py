"""Cost of the Rerun views: the live sink on a real-time-like loop, and `dea-twin view` throughput.

Run:  /work/venv/bin/python bench/bench_viz.py [--repeats 3] [--loop-s 2] [--bag-rows 200000]

1. Feed cost: µs per `RerunSink.feed_sample` call (worker running, saving to a
   temporary .rrd), against a plain Python call with the same arguments.
2. Loop lag: a 1 kHz fixed-rate loop that integrates 10 steps of dt = 1e-4 s per
   tick (the node's work) and feeds one sample every `--feed-every` ticks; lag =
   wake-up time − deadline. p50/p99/max with and without the sink, round-robin in
   the same run; the ratio is the median of the per-repeat p99 ratios.
3. View throughput: a synthetic bag of `--bag-rows` states; rows/s of read_bag,
   of log_bag, and of the whole `view`, against decoding the same bag with
   mcap_ros2's generic decoder (the baseline).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def feed_cost(n: int, tmp: Path) -> tuple[float, float, float]:
    """µs per feed_sample with the worker paused (queue full: drop-oldest), with it running, and per plain call."""
    from dea_twin.viz.sink import RerunSink

    y = np.array([3.0, 0.1, 3.0, 3.0, 3.0])
    s4 = np.array([1.0, 2.0, 3.0, 4.0])

    def noop(t_s, u_V, y, dy=None, stresses=None):
        return True

    t0 = time.perf_counter()
    for i in range(n):
        noop(i * 1e-3, 2000.0, y, stresses=s4)
    base = (time.perf_counter() - t0) / n
    out = []
    for running in (False, True):
        # a queue of the size a node would use: paused, it fills and then drops the oldest
        sink = RerunSink(save_path=tmp / f"feed{running}.rrd", queue_size=4096, start=running)
        sink.wait_ready(10 if running else 0)
        t0 = time.perf_counter()
        for i in range(n):
            sink.feed_sample(i * 1e-3, 2000.0, y, stresses=s4)
        out.append((time.perf_counter() - t0) / n)
        sink.start()
        sink.close()
    return out[0] * 1e6, out[1] * 1e6, base * 1e6


def loop_lag(duration_s: float, feed_every: int, sink) -> np.ndarray:
    """Lateness (s) of each tick of a 1 kHz loop doing 10 integrator steps per tick."""
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.model import stresses

    rp = resolve("vhb4910")
    integ = FixedStepDP5(rp.params, 1e-4)
    integ.advance_held(2000.0, 10)  # compile / warm up
    period = 1e-3
    n = int(duration_s / period)
    lag = np.empty(n)
    t_next = time.perf_counter() + period
    for k in range(n):
        while True:  # sleep most of the way, spin the rest
            rem = t_next - time.perf_counter()
            if rem <= 0:
                break
            if rem > 2e-4:
                time.sleep(rem - 1.5e-4)
        now = time.perf_counter()
        lag[k] = now - t_next
        u = 2000.0 + 2000.0 * np.sin(2 * np.pi * integ.t_s)
        integ.advance_held(u, 10)
        if k % feed_every == 0:  # the node builds the sample either way (it publishes it)
            y = integ.y
            s = stresses(y, u, rp.params)
            if sink is not None:
                sink.feed_sample(integ.t_s, u, y, integ.f, s)
        t_next += period
        if now - t_next > 0.05:  # far behind (a stall): do not try to catch up
            t_next = now + period
    return lag


def make_bag(path: Path, rows: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from support.testbag import write_bag   # a test helper, not part of the package

    t = np.arange(rows) * 0.01
    u = 2000 + 2000 * np.sin(2 * np.pi * 0.1 * t)
    lam = 3 + 0.1 * np.sin(2 * np.pi * 0.1 * t - 0.3)
    y = np.column_stack([lam, np.gradient(lam, t), lam, lam, lam])
    s = np.tile([1.0, 2.0, 3.0, 4.0], (rows, 1))
    write_bag(path, t, u, y, stresses=s, cmd_every=1,
              diagnostics=[(float(k), 0, "dea", "ok", {"real_time_factor": "300"})
                           for k in range(int(t[-1]))])


def view_throughput(path: Path, out: Path) -> dict:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from dea_twin.viz.bagview import log_bag, read_bag
    from dea_twin.viz.blueprint import EntityPaths, default_blueprint
    from dea_twin.viz.sink import SinkOptions, open_recording
    from dea_twin.viz.writer import ViewWriter

    t0 = time.perf_counter()
    n = 0
    with open(path, "rb") as f:
        for _s, ch, _m, _msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/state"]):
            n += 1
    t_generic = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = read_bag(path)
    t_read = time.perf_counter() - t0
    paths = EntityPaths("/dea")
    opened = open_recording(SinkOptions(save_path=out), blueprint=default_blueprint(paths))
    t0 = time.perf_counter()
    info = log_bag(ViewWriter(opened.rec, paths), data)
    opened.rec.flush()
    opened.rec.disconnect()
    t_log = time.perf_counter() - t0
    rows = data.t_s.size
    assert rows == n
    return {"rows": rows, "generic_decode_s": t_generic, "read_s": t_read, "log_s": t_log,
            "frames": info["frames"], "rrd_MB": out.stat().st_size / 1e6}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--loop-s", type=float, default=2.0, help="seconds per loop run")
    ap.add_argument("--feed-every", type=int, default=4, help="feed one sample every N ticks (4: 250 Hz)")
    ap.add_argument("--feed-calls", type=int, default=100_000)
    ap.add_argument("--bag-rows", type=int, default=200_000)
    a = ap.parse_args(argv)
    from dea_twin.viz.sink import RerunSink

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        feeds = [feed_cost(a.feed_calls, tmp) for _ in range(a.repeats)]
        paused, running, plain = (statistics.median(f[i] for f in feeds) for i in range(3))
        print(f"feed_sample: {paused:.2f} µs/call with the worker paused (ratio to a plain call "
              f"{statistics.median(f[0] / f[2] for f in feeds):.0f}), {running:.2f} µs/call while "
              f"the worker logs the same stream; plain call {plain:.2f} µs; median of {a.repeats}")

        p99s = {"none": [], "sink": []}
        stats = {"none": [], "sink": []}
        dropped = 0
        for r in range(a.repeats):
            for variant in ("none", "sink"):
                sink = None
                if variant == "sink":
                    sink = RerunSink(save_path=tmp / f"loop{r}.rrd")
                    sink.wait_ready(10)
                lag = loop_lag(a.loop_s, a.feed_every, sink)
                if sink is not None:
                    sink.close()
                    dropped += sink.dropped
                p99s[variant].append(float(np.percentile(lag, 99)))
                stats[variant].append((np.percentile(lag, 50), np.percentile(lag, 99), lag.max()))
        for v in ("none", "sink"):
            p50, p99, mx = (statistics.median(s[i] for s in stats[v]) for i in range(3))
            print(f"1 kHz loop lag, {'with the sink' if v == 'sink' else 'no sink     '}: "
                  f"p50 {p50 * 1e6:7.1f} µs  p99 {p99 * 1e6:7.1f} µs  max {mx * 1e6:8.1f} µs")
        ratios = [s / n for s, n in zip(p99s["sink"], p99s["none"])]
        print(f"p99 lag ratio with/without the sink: {statistics.median(ratios):.2f} "
              f"(per repeat {', '.join(f'{x:.2f}' for x in ratios)}); samples dropped {dropped}")

        bag = tmp / "long.mcap"
        t0 = time.perf_counter()
        make_bag(bag, a.bag_rows)
        print(f"synthetic bag: {a.bag_rows} states in {time.perf_counter() - t0:.1f} s, "
              f"{bag.stat().st_size / 1e6:.1f} MB")
        res = view_throughput(bag, tmp / "long.rrd")
        rows = res["rows"]
        total = res["read_s"] + res["log_s"]
        print(f"view: read_bag {rows / res['read_s']:,.0f} rows/s, log_bag {rows / res['log_s']:,.0f} "
              f"rows/s ({res['frames']} frames), whole view {rows / total:,.0f} rows/s, "
              f"{res['rrd_MB']:.1f} MB .rrd")
        print(f"baseline: mcap_ros2 generic decode of the state topic {rows / res['generic_decode_s']:,.0f} "
              f"rows/s; read_bag is {res['generic_decode_s'] / res['read_s']:.1f}x faster")
    return 0


if __name__ == "__main__":
    sys.exit(main())
