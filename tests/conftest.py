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

