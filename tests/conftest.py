"""Shared fixtures: presets and the paper's excitation."""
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
