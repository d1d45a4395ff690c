"""Disk full while recording: the twin records onto a small tmpfs until it fills.

    python bench/reliability/disk_full.py --runs 3 --size-kib 192 --out disk_full.json

Needs root (it mounts a tmpfs of ``--size-kib`` KiB). Each run starts the twin with
``record_path`` on the tmpfs in a ROS domain of its own (localhost only), and a client in this
process that sends a few commands and watches ``/diagnostics``. Checked per run:

* the node reports ERROR on its ``<node>: recorder`` status, naming the full disk;
* it keeps publishing ``state`` after that and still applies a new command;
* the records after the failure are counted as dropped (``bag_dropped`` reaches 100);
* it exits cleanly on SIGINT;
* the part of the bag written before the disk filled opens, ``bag recover`` makes it complete,
  and it replays bit for bit against the twin.

Run it under ``flock /tmp/dea_cpu.lock`` on a shared machine.
"""
from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))

WAIT_S = 90.0


class MountError(RuntimeError):
    pass


def mount_tmpfs(where: Path, size_kib: int) -> None:
    where.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(where)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise MountError(f"cannot mount a tmpfs at {where}: {p.stderr.strip() or p.returncode}")


def umount(where: Path) -> None:
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


def one_run(work: Path, size_kib: int, ns: str = "/df") -> dict:
    """One disk-full run; the figures, and AssertionError on a broken guarantee."""
    from support.twin_graph import twin_graph

    from dea_twin.bag.reader import recover, scan
    from dea_twin.bag.replay import replay

    mnt = work / "tmpfs"
    mount_tmpfs(mnt, size_kib)
    out: dict = {"size_kib": size_kib}
    try:
        bag = mnt / "full.mcap"
        with twin_graph({ns: (f"record_path:={bag}",)}) as (procs, clients):
            c, p = clients[ns], procs[ns]
            c.wait(lambda: len(c.states) > 0, "a first state")
            c.wait_matched()
            t0 = time.monotonic()
            for v in (1000.0, 2500.0, 3500.0):
                c.send_until_applied(v)

            def error_status():
                with c.cond:
                    return next((d for d in c.diag if "recorder" in d and d["recorder"][0] == 2),
                                None)
            c.wait(lambda: error_status() is not None, "an ERROR recorder status", WAIT_S)
            d = error_status()
            out["error_after_s"] = round(time.monotonic() - t0, 2)
            out["recorder_message"] = d["recorder"][1]
            out["recorder_values"] = d["recorder"][2]
            assert "disk full" in d["recorder"][1] or "ENOSPC" in d["recorder"][1], d["recorder"]
            assert d["integrator"][0] in (0, 1), d["integrator"]     # still integrating
            n0 = len(c.states)
            c.wait(lambda: len(c.states) > n0 + 100, "states after the disk filled")
            # every record after the failure is counted as dropped, and the status stays ERROR
            later = c.next_in(c.diag, lambda d: "recorder" in d
                              and int(d["recorder"][2]["bag_dropped"]) >= 100,
                              "a recorder status counting 100 dropped records", WAIT_S)
            out["dropped_later"] = int(later["recorder"][2]["bag_dropped"])
            assert later["recorder"][0] == 2, later["recorder"]
            out["applied_after_full"] = c.send_until_applied(1500.0)[0]
            p.send_signal(signal.SIGINT)
            rc = p.wait(30)
            err = p.stderr.read()
            out["exit_status"] = rc
            assert rc == 0 and "Traceback" not in err, err[-2000:]
        kept = work / "full.mcap"
        shutil.copyfile(bag, kept)
    finally:
        umount(mnt)
    res = scan(kept)
    out["bytes"] = res.size_bytes
    out["complete"] = res.complete
    out["messages_readable"] = res.message_count
    rec = work / "full.recovered.mcap"
    _, n = recover(kept, rec)
    assert scan(rec).complete
    rep = replay(rec, "twin")
    out["states_replayed"] = rep["messages_compared"]
    out["replay_bitwise"] = bool(rep["bitwise_equal"])
    assert rep["bitwise_equal"], rep
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--size-kib", type=int, default=192)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    results, failures = [], 0
    for i in range(a.runs):
        work = Path(tempfile.mkdtemp(prefix="dea_diskfull_"))
        try:
            r = one_run(work, a.size_kib + 64 * i)
        except MountError as exc:
            print(f"disk_full: {exc} (needs root)", file=sys.stderr)
            return 2
        except (AssertionError, TimeoutError) as exc:
            r, failures = {"failed": str(exc)[:2000]}, failures + 1
        finally:
            shutil.rmtree(work, ignore_errors=True)
        results.append(r)
        print(json.dumps(r))
    ok = [r for r in results if "failed" not in r]
    print(f"{len(results)} disk-full runs: {len(ok)} reported ERROR, kept publishing, exited 0 "
          f"and replayed bit for bit; {failures} failed")
    if a.out:
        Path(a.out).write_text(json.dumps({"runs": results, "failures": failures}, indent=2))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
