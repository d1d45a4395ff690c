"""SIGKILL the recording twin at random moments; recover and replay every bag.

    python bench/reliability/kill_trials.py --trials 50 --seed 1 --out kill_trials.json

Each trial starts the twin node in a ROS domain of its own (localhost only) with
``record_path`` set, while a driver publishes a 1 Hz sine at 200 Hz on its ``voltage_cmd``;
once the bag file exists it waits a random time (uniform in ``[0, --max-wait]`` s; some kills
land in the first chunk, before any is closed) and kills the node with SIGKILL. Then:

1. ``scan`` (what ``dea-twin bag info`` reads): the file must open; it is incomplete.
2. ``recover`` into a new file: it must be complete and hold every readable message.
3. ``replay(recovered, "twin")``: every recorded state must be reproduced bit for bit.
4. Data lost to the kill: wall seconds from the last recorded message to the kill, and bytes
   of the file after its last complete record (``size - stop_offset``).

Prints one line per trial and a summary; ``--out`` writes everything as JSON. Run it under
``flock /tmp/dea_cpu.lock`` on a shared machine: it starts ROS processes.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import start_driver, start_node, stop, wait_for  # noqa: E402


def one_trial(i: int, domain: int, work: Path, wait_s: float, *, startup_s: float = 60.0) -> dict:
    from dea_twin.bag.reader import BagReadError, recover, scan
    from dea_twin.bag.replay import ReplayError, replay

    bag = work / f"kill{i}.mcap"
    log = open(work / f"kill{i}.log", "w+")
    node = start_node(domain, f"record_path:={bag}", log=log)
    out: dict = {"trial": i, "wait_s": round(wait_s, 4)}
    try:
        def started():
            if node.poll() is not None:
                log.seek(0)
                raise RuntimeError(f"the node exited with {node.returncode}: {log.read()[-2000:]}")
            return bag.exists() and bag.stat().st_size > 0
        wait_for(started, startup_s, "the bag file")
        time.sleep(wait_s)
        assert node.poll() is None, "the node died before the kill"
        kill_ns = time.time_ns()
        node.send_signal(signal.SIGKILL)
        node.wait(10)
    finally:
        stop(node)
        log.close()
    size = bag.stat().st_size
    out["size_bytes"] = size
    try:
        res = scan(bag)
    except BagReadError as exc:     # the kill came before the header record was written
        out.update(opened=False, error=str(exc), lost_bytes=size, lost_s=None)
        return out
    out["opened"] = True
    out["complete"] = res.complete
    out["messages"] = res.message_count
    stop_at = res.stop_offset if res.stop_offset is not None else size
    out["lost_bytes"] = size - stop_at
    lasts = [c.last_ns for c in res.channels.values() if c.last_ns is not None]
    out["lost_s"] = (kill_ns - max(lasts)) / 1e9 if lasts else None
    if lasts and out["lost_s"] is not None:
        span_s = (max(lasts) - min(c.first_ns for c in res.channels.values()
                                   if c.first_ns is not None)) / 1e9
        # messages lost, estimated at the recorded rate (the kill keeps no count)
        out["lost_messages_est"] = (round(res.message_count / span_s * out["lost_s"])
                                    if span_s > 0 else None)
    rec = work / f"kill{i}.recovered.mcap"
    try:
        _, n = recover(bag, rec)
    except BagReadError as exc:
        out.update(recovered=False, error=str(exc))
        return out
    again = scan(rec)
    out["recovered"] = again.complete and again.message_count == n == res.message_count
    try:
        rep = replay(rec, "twin")
        out["replay_bitwise"] = bool(rep["bitwise_equal"])
        out["states_replayed"] = rep["messages_compared"]
        out["applied_inputs"] = rep["applied_inputs"]
    except ReplayError as exc:      # killed before any state or the metadata was flushed
        out["replay_bitwise"] = None
        out["replay_error"] = str(exc)
    return out


def run_trials(n: int, seed: int, work: Path, max_wait_s: float = 3.0,
               domain: int | None = None, log=print) -> dict:
    rng = random.Random(seed)
    domain = domain if domain is not None else 150 + os.getpid() % 50
    driver = start_driver(domain, "sine:offset=2000,amplitude=2000,freq=1", 200.0)
    trials = []
    try:
        for i in range(n):
            r = one_trial(i, domain, work, rng.uniform(0.0, max_wait_s))
            trials.append(r)
            log(json.dumps(r))
            for f in [*work.glob(f"kill{i}*.mcap"), *work.glob(f"kill{i}.log")]:
                f.unlink()
    finally:
        stop(driver)
    return summarize(trials, seed, max_wait_s)


def summarize(trials: list[dict], seed: int, max_wait_s: float) -> dict:
    opened = [t for t in trials if t.get("opened")]
    replayed = [t for t in opened if t.get("replay_bitwise") is not None]
    lost_s = [t["lost_s"] for t in opened if t.get("lost_s") is not None]
    lost_b = [t["lost_bytes"] for t in opened]
    return {
        "trials": len(trials), "seed": seed, "max_wait_s": max_wait_s,
        "opened": len(opened),
        "recovered_complete": sum(1 for t in opened if t.get("recovered")),
        "replayed": len(replayed),
        "replayed_bitwise": sum(1 for t in replayed if t["replay_bitwise"]),
        "not_replayable_early_kill": sum(1 for t in opened if t.get("replay_bitwise") is None),
        "lost_s": _stats(lost_s), "lost_bytes": _stats(lost_b),
        "lost_messages_est": _stats([t["lost_messages_est"] for t in opened
                                     if t.get("lost_messages_est") is not None]),
        "failures": [t for t in trials if t.get("opened") is False
                     or t.get("recovered") is False or t.get("replay_bitwise") is False],
        "details": trials,
    }


def _stats(xs: list[float]) -> dict:
    if not xs:
        return {}
    xs = sorted(xs)
    return {"n": len(xs), "min": xs[0], "median": statistics.median(xs),
            "p90": xs[min(len(xs) - 1, int(0.9 * len(xs)))], "max": xs[-1],
            "mean": statistics.fmean(xs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-wait", type=float, default=3.0,
                    help="kill at a uniform random time in [0, MAX] s after the bag appears")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--keep", default=None, help="work in this folder (default: a temp one)")
    a = ap.parse_args(argv)
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="dea_kill_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    try:
        s = run_trials(a.trials, a.seed, work, a.max_wait)
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    s["wall_s"] = round(time.monotonic() - t0, 1)
    if a.out:
        Path(a.out).write_text(json.dumps(s, indent=2))
    ls, lb = s["lost_s"], s["lost_bytes"]
    print(f"{s['trials']} kills: {s['opened']} bags opened, {s['recovered_complete']} recovered "
          f"complete, {s['replayed_bitwise']}/{s['replayed']} replayed bit for bit "
          f"({s['not_replayable_early_kill']} killed before a state was flushed); "
          f"lost per kill: {ls.get('median', float('nan')):.3f} s median, "
          f"{ls.get('max', float('nan')):.3f} s max, {lb.get('median', 0):.0f} B median, "
          f"{lb.get('max', 0):.0f} B max; {len(s['failures'])} failures; {s['wall_s']} s")
    return 1 if s["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
