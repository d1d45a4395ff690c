"""Cold and warm start of the twin node, this tree beside a baseline revision, in the same run.

A start is ``python -m dea_twin.node`` (autostart) until it logs ``configured``: Python and
ROS imports, the configure and its first kernel step, which compiles the numba kernels when
their cache is empty (cold) or loads them from it (warm). Each tree gets a numba cache
directory of its own (``NUMBA_CACHE_DIR``), empty for the cold start and kept for the warm
one. Configurations: the single twin, and a bank of 8 actuators. Printed per start: the
seconds to ``configured`` and whether the node said it was compiling before it (it must on
a cold start, and must not on a warm one). Last, ``dea-twin warmup`` of this tree from an
empty cache: every kernel set compiled side by side, what a first run then no longer waits for.

The baseline (``--baseline``, default ``main``) is exported with ``git archive`` into a
temporary directory and put first on PYTHONPATH; ``--baseline none`` runs this tree only.

    python bench/bench_cold_start.py [--baseline REV|none] [--configs single,bank] [--no-warmup]

Numbers depend on the machine and on what else runs on it (measure on a quiet one).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from baseline import export_tree

CONFIGS = {"single": [], "bank": ["-p", "actuators:=[a0,a1,a2,a3,a4,a5,a6,a7]"]}


def start_once(tree: Path | None, cache: str, config: str, domain: int,
               timeout_s: float = 600.0) -> dict:
    """Seconds from spawn to the node's ``configured`` line; whether it said ``compiling``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", RCUTILS_LOGGING_BUFFERED_STREAM="0")
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "dea_twin.node", "--ros-args", "-r",
                             "__ns:=/cold", *CONFIGS[config]], env=env, cwd=tempfile.gettempdir(),
                            stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    said, configured = [], threading.Event()
    out = {"configured_s": float("nan"), "compiling": False}

    def read() -> None:
        for line in proc.stdout:
            said.append(line)
            if "compiling the numba kernels" in line:
                out["compiling"] = True
            if "configured" in line and not configured.is_set():
                out["configured_s"] = time.monotonic() - t0
                configured.set()
    th = threading.Thread(target=read, daemon=True)
    th.start()
    ok = configured.wait(timeout_s)
    proc.send_signal(2)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
    th.join(5)
    if not ok:
        raise RuntimeError(f"no `configured` line in {timeout_s:g} s: {''.join(said[-5:])}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default="main", help="git revision of the baseline, or none")
    ap.add_argument("--configs", default="single,bank", help="single,bank")
    ap.add_argument("--no-warmup", action="store_true", help="skip timing `dea-twin warmup`")
    a = ap.parse_args(argv)
    configs = [c for c in a.configs.split(",") if c]
    if any(c not in CONFIGS for c in configs):
        print(f"bench_cold_start: error: --configs takes {','.join(CONFIGS)}", file=sys.stderr)
        return 2
    domain = 160 + os.getpid() % 40
    with tempfile.TemporaryDirectory(prefix="dea_bench_cold_") as work:
        trees = [("new", None)]
        if a.baseline != "none":
            trees.insert(0, (f"base {a.baseline}", export_tree(a.baseline, work)))
        print(f"node start to `configured`, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
        rows = []
        for config in configs:
            for label, tree in trees:
                cache = tempfile.mkdtemp(prefix="numba_", dir=work)
                for kind in ("cold", "warm"):
                    domain += 1
                    r = start_once(tree, cache, config, domain)
                    rows.append((config, label, kind, r))
                    print(f"  {config:>6s} {label:>10s} {kind}: {r['configured_s']:6.1f} s, "
                          f"said compiling: {'yes' if r['compiling'] else 'no'}", flush=True)
        print("\nsummary (s to `configured`):")
        print(f"  {'config':>6s} {'code':>10s} {'cold':>7s} {'warm':>7s}  notice on cold / warm")
        for config in configs:
            for label, _ in trees:
                got = {k: r for c, lb, k, r in rows if c == config and lb == label}
                ok = got["cold"]["compiling"] and not got["warm"]["compiling"]
                print(f"  {config:>6s} {label:>10s} {got['cold']['configured_s']:7.1f} "
                      f"{got['warm']['configured_s']:7.1f}  "
                      f"{'yes' if got['cold']['compiling'] else 'NO'} / "
                      f"{'yes' if got['warm']['compiling'] else 'no'}{'' if ok else '  (WRONG)'}")
        if not a.no_warmup:
            cache = tempfile.mkdtemp(prefix="numba_", dir=work)
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            t0 = time.monotonic()
            r = subprocess.run([sys.executable, "-m", "dea_twin", "warmup"], env=env,
                               capture_output=True, text=True)
            print(f"\n`dea-twin warmup` (this tree, empty cache): {time.monotonic() - t0:.1f} s, "
                  f"exit {r.returncode}")
            for line in r.stdout.splitlines()[1:-1]:
                print(f"  {line.strip()}")
            domain += 1
            for config in configs:
                domain += 1
                s = start_once(None, cache, config, domain)
                print(f"  then {config} node start: {s['configured_s']:.1f} s, said compiling: "
                      f"{'yes' if s['compiling'] else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
