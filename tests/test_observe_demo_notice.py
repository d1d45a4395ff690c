"""`dea-twin demo --observe` says when it compiles its kernels (the twin's and the filter's),
as `dea-twin demo` does: the notice comes before the run, and the filter's kernels are
compiled inside it (the estimator warms them when the twin is configured), not silently
during the run."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
from support.domains import free_domain

from dea_twin import kernel

pytestmark = pytest.mark.ros

# every kernel reported as uncached (the cache index is what decides; here it is faked so the
# run need not compile for minutes), then the demo as the CLI runs it
_RUN = """
import sys
import dea_twin.jitcache as j
j.uncached = lambda ds: [d.py_func.__qualname__ for d in ds if getattr(d, "py_func", None)]
from dea_twin.cli import main
sys.exit(main(["demo", "--observe", "--duration", "1", "--drift-at", "0.5", "--out", sys.argv[1]]))
"""


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_the_observe_demo_says_it_compiles_its_kernels_before_the_run(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    r = subprocess.run([sys.executable, "-c", _RUN, str(tmp_path / "obs")], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    head = next(i for i, t in enumerate(lines) if "compiling the numba kernels" in t)
    done = next(i for i, t in enumerate(lines) if "compiled in" in t)
    run = next(i for i, t in enumerate(lines) if t.startswith("dea-twin demo --observe: plant"))
    assert lines[head].startswith("dea-twin demo --observe: compiling the numba kernels "
                                  "(run_held_ws7, aug_jacobian, propagate_cov, joseph_update, "
                                  "is_spd, symmetrize)")
    assert head < done < run, lines


_NODE = """
import sys
import dea_twin.jitcache as j
j.uncached = lambda ds: [d.py_func.__qualname__ for d in ds if getattr(d, "py_func", None)]
from dea_twin.node.process import main
main(sys.argv[1:])
"""


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_the_node_with_its_estimator_says_it_compiles_the_filter_with_the_twin_at_configure():
    import queue
    import signal
    import threading
    import time
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-c", _NODE, "--ros-args", "-p", "estimator:=true"],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(t) for t in p.stdout], daemon=True).start()
    seen: list[str] = []
    try:
        end = time.monotonic() + 120
        while not any("configured: " in t for t in seen):
            assert time.monotonic() < end and p.poll() is None, seen
            try:
                seen.append(lines.get(timeout=1.0))
            except queue.Empty:
                pass
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)
    head = next(i for i, t in enumerate(seen) if "compiling the numba kernels" in t)
    done = next(i for i, t in enumerate(seen) if "dea-twin node: compiled in" in t)
    conf = next(i for i, t in enumerate(seen) if "configured: " in t)
    assert ("dea-twin node: compiling the numba kernels (run_held_ws7, aug_jacobian, "
            "propagate_cov, joseph_update, is_spd, symmetrize), once: ~26 s") in seen[head], seen
    assert head < done < conf and p.returncode == 0, seen
