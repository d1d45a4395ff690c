"""Every sample bag in ``bags/`` must still replay: bit for bit against the twin, and within
the tolerance its ``bags/README.md`` line gives (default 1e-6) against the scipy reference."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from dea_twin.bag.replay import replay

BAGS = Path(__file__).resolve().parents[1] / "bags"
SAMPLES = sorted(BAGS.glob("*.mcap"))


def _tolerance(name: str) -> float:
    readme = BAGS / "README.md"
    if readme.is_file():
        for line in readme.read_text().splitlines():
            if name in line:
                m = re.search(r"tolerance\s*[=:]?\s*([0-9.eE+-]+)", line)
                if m:
                    return float(m.group(1))
    return 1e-6


def test_the_sample_bags_are_there():
    assert len(SAMPLES) >= 2, f"sample bags missing from {BAGS}"


@pytest.mark.parametrize("path", SAMPLES, ids=[p.name for p in SAMPLES])
def test_sample_bag_replays_bit_for_bit(path):
    rep = replay(path, "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep.get("first_mismatch")


@pytest.mark.parametrize("path", SAMPLES, ids=[p.name for p in SAMPLES])
def test_sample_bag_matches_the_reference(path):
    rep = replay(path, "reference", tolerance=_tolerance(path.name))
    assert rep["passed"], rep["states"]
