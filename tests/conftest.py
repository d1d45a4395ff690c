"""Shared fixtures: presets, the paper's excitation, and set-ups that several modules use."""
import pytest

from dea_twin.config import load_preset
from dea_twin.signals import parse_waveform


@pytest.fixture(scope="session")
def vhb():
    return load_preset("vhb4910")


@pytest.fixture(scope="session")
def seed():
    return load_preset("seed-paper-trends")


@pytest.fixture(scope="session")
def paper_sine():
    return parse_waveform("sine:offset=2000,amplitude=2000,freq=0.1")


@pytest.fixture(scope="session")
def foxglove_js(tmp_path_factory):
    """Foxglove's readers and client, installed once per session (skipped without Node.js:
    an external tool, not a dependency of the package)."""
    from support import foxglove_js as js
    why = js.missing_tools()
    if why:
        pytest.skip(why)
    return js.install(tmp_path_factory.mktemp("foxglove_js"))


@pytest.fixture(scope="session")
def lifecycle_recording(tmp_path_factory):
    """``(bag, watch)`` of the lifecycle scenario recorded once, with ``/clock``."""
    from support.inproc import run_lifecycle_session
    return run_lifecycle_session(tmp_path_factory.mktemp("seg"), publish_clock=True)


def pytest_sessionstart(session):
    """Before parallel workers start: compile the kernels that are not cached yet, side by side."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from support import warm_kernels
    from support.compiled import NUMBA_OFF

    cfg = session.config
    if NUMBA_OFF or hasattr(cfg, "workerinput") or not getattr(cfg.option, "numprocesses", None):
        return   # a worker, or a run in one process: kernels compile on first use
    todo = [w for w in warm_kernels.SOURCES if not warm_kernels.is_cached(w)]
    here = Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(here.parent), str(here)]))
    procs = [subprocess.Popen([sys.executable, "-m", "support.warm_kernels", w], cwd=here, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for w in todo]
    for w, p in zip(todo, procs):
        out, _ = p.communicate(timeout=900)
        assert p.returncode == 0, f"compiling the {w} kernel failed:\n{out[-3000:]}"


#: The modules that take longest (scipy reference runs, README's commands, bank graphs),
#: started first so that the two workers finish together instead of one waiting on the last
#: long module. Only the order changes; a module's own tests keep theirs.
LONG_MODULES = ("test_readme_commands", "test_integrate", "test_node_bank_processes",
                "test_bag_bank", "test_analysis", "test_node_observer", "test_bag_samples",
                "test_simulate_cli", "test_observer", "test_fit", "test_bag_ros", "test_fuzz_bags",
                "test_fuzz_inputs", "test_node")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONG_MODULES)}
    items.sort(key=lambda it: rank.get(it.module.__name__.rpartition(".")[2], len(rank)))
