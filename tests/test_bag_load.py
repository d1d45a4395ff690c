"""The lenient bag scan the views read through (dea_twin.bag.load.scan_bag): any bag, the
twin's or another recorder's, whole or cut short."""
from __future__ import annotations

import numpy as np
import pytest

from dea_twin.bag import contract as C
from dea_twin.bag.load import scan_bag
from dea_twin.config import resolve_bank
from support.synth import write_synthetic_bank, write_synthetic_run
from support.testbag import write_bag

TYPES = (C.STATE_TYPE, C.APPLIED_TYPE)


class Refused(ValueError):
    pass


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    # small chunks: a cut keeps the ones before it
    return write_synthetic_run(tmp_path_factory.mktemp("load") / "run.mcap", n_steps=3000,
                               commands=((100, 2000.0), (1200, 500.0), (2500, 3000.0)),
                               chunk_size=4096)


def test_a_twin_bag_gives_its_record_topics_clock_and_applied_rows(run):
    bag = scan_bag(run.path, types=TYPES)
    assert bag.complete and bag.cut == ""
    assert bag.clock() == (run.epoch_ns, run.dt_ns)
    assert bag.topics["state"] == C.STATE_TOPIC and bag.types[C.STATE_TOPIC] == C.STATE_TYPE
    assert bag.applied_rows(bag.topics["applied_input"]) == [(a.step, a.voltage_V)
                                                             for a in run.applied]
    assert len(bag.messages[C.STATE_TOPIC]) == len(run.state_steps)
    # only the types asked for are kept
    assert set(bag.messages) <= {t for t, ty in bag.types.items() if ty in TYPES}
    assert bag.actuators() is None


def test_a_cut_short_bag_gives_its_readable_part_and_says_where_it_stops(run, tmp_path):
    data = open(run.path, "rb").read()
    n = len(data) * 2 // 3
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:n])
    whole = scan_bag(run.path, types=TYPES)
    bag = scan_bag(cut, types=TYPES)
    assert not bag.complete and f"{str(cut)!r} is incomplete (" in bag.cut
    assert f"at byte {bag.scan.stop_offset})" in bag.cut and bag.scan.stop_offset <= n
    states = bag.messages[C.STATE_TOPIC]
    assert 0 < len(states) < len(whole.messages[C.STATE_TOPIC])
    assert states == whole.messages[C.STATE_TOPIC][:len(states)]
    rows = bag.applied_rows(C.APPLIED_TOPIC)
    assert rows == whole.applied_rows(C.APPLIED_TOPIC)[:len(rows)]


def test_a_foreign_bag_needs_no_record_and_its_bare_rows_decode(tmp_path):
    t = np.arange(5) * 0.01
    y = np.column_stack([np.full(5, 3.0), np.zeros(5), np.full((5, 3), 3.0)])
    plain = tmp_path / "plain.mcap"
    write_bag(plain, t, np.zeros(5), y)
    bag = scan_bag(plain, types=TYPES)
    assert bag.run == {} and bag.topics == {} and bag.clock() is None
    assert bag.drive_spec() is None and bag.applied_rows("/applied_input") == []
    rows = tmp_path / "rows.mcap"
    write_bag(rows, t, np.zeros(5), y, namespace="/dea1",
              applied=(0, 10_000_000, [(0, 0.0, 0), (2, 1500.0, 1)]))
    bag = scan_bag(rows, types=TYPES)
    assert bag.clock() == (0, 10_000_000) and bag.topics == {}
    assert bag.applied_rows("/dea1/applied_input") == [(0, 0.0), (2, 1500.0)]


def test_a_bank_bag_gives_each_actuators_rows(tmp_path):
    names = ("left", "right")
    b = resolve_bank("vhb4910", None, names)
    syn = write_synthetic_bank(tmp_path / "bank.mcap", list(b.actuators), names, n_steps=400,
                               commands=((50, 0, 1000.0), (120, 1, 2500.0), (300, 0, 0.0)))
    bag = scan_bag(syn.path, types=TYPES)
    assert bag.actuators() == list(names)
    topic = bag.topics["applied_input"]
    for i in range(2):
        assert bag.applied_rows(topic, i) == [(a.step, a.voltage_V) for a in syn.applied
                                              if a.actuator == i]


def test_unreadable_and_empty_files_are_one_line_in_the_callers_error(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(Refused, match=r"^`BAG` '.*empty.mcap' is empty \(0 bytes\): nothing"):
        scan_bag(empty, types=TYPES, error=Refused)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(Refused) as err:
        scan_bag(junk, types=TYPES, error=Refused)
    assert "\n" not in str(err.value)
