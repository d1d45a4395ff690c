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
    assert rep["passed"], (rep.get("outputs"), rep["notes"])      # the output topics too


@pytest.mark.parametrize("path", SAMPLES, ids=[p.name for p in SAMPLES])
def test_sample_bag_matches_the_reference(path):
    rep = replay(path, "reference", tolerance=_tolerance(path.name))
    assert rep["passed"], rep["states"]


PLANT = BAGS / "plant_drift_200hz.mcap"


def test_the_plant_sample_is_what_its_script_writes(tmp_path):
    """bags/make_plant_sample.py regenerates the committed bag: the same records and
    messages, bit for bit (the chunk boundaries follow the writer thread's flushes)."""
    import runpy

    from dea_twin.bag.reader import scan
    script = runpy.run_path(str(BAGS / "make_plant_sample.py"))
    out = tmp_path / PLANT.name               # the file name is stored in the rosbag2 record
    assert script["main"](str(out)) == 0
    new, old = scan(out, keep_all=True), scan(PLANT, keep_all=True)
    assert new.complete and old.complete
    for name in ("rosbag2", "dea_twin", "dea_twin_events"):
        assert new.metadata_record(name) == old.metadata_record(name), name
    assert new.messages.keys() == old.messages.keys()
    for topic in old.messages:
        assert new.messages[topic] == old.messages[topic], topic


def test_the_plant_sample_estimate_finds_the_drop():
    """What bags/README.md says `dea-twin estimate` shows on it: an ERROR episode after the
    μ_α drop at t = 2 s, OK again at the end, mu_alpha_scale near the plant's 0.8."""
    from dea_twin.observer.offline import estimate_bag
    bag, res = estimate_bag(PLANT)
    assert bag.topic == "/measurement" and len(res.updates) == 800
    levels = [lv for lv, _ in res.mismatch]
    t = [(s - bag.meta.epoch_ns) * 1e-9 for s, _ in bag.measurements]
    assert max(lv for lv, ti in zip(levels, t) if ti < 2.0) == 0     # no false alarm
    assert max(lv for lv, ti in zip(levels, t) if 2.0 <= ti < 2.5) == 2
    assert levels[-1] == 0
    est = res.estimates[-1]
    assert abs(est.params[0] - 0.8) < max(0.02, 3 * est.params_std[0]), est.params
