"""Recordings that survive the node's lifecycle: every file replays bit for bit.

An in-process :class:`DeaTwinNode` (its own rclpy context, lockstep at a few times real time,
``record_path`` set) is driven through pause/resume, reset, deactivate/activate and
cleanup/configure; commands go through the node's own command callback. One file per run
of the integrator: deactivate/activate continues ``run.mcap``; cleanup/configure starts
``run.1.mcap``. Every wait has a deadline.
"""
from __future__ import annotations

import json

import pytest
from support.inproc import run_lifecycle_session

from dea_twin.bag.reader import scan
from dea_twin.bag.replay import replay

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def session(lifecycle_recording):
    return lifecycle_recording


def test_one_file_per_run_of_the_integrator(session):
    bag, w = session
    files = sorted(p.name for p in bag.parent.glob("*.mcap"))
    assert files == ["run.1.mcap", "run.mcap"], files
    assert len(w.infos) == 3                 # three activations
    assert [i.first_step == 0 for i in w.infos] == [True, False, True]


@pytest.mark.parametrize("name", ["run.mcap", "run.1.mcap"])
def test_every_file_replays_bit_for_bit(session, name):
    bag, _ = session
    rep = replay(bag.parent / name, "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["messages_compared"] >= 30, rep   # the scenario waits for 30+ states per file
    assert not rep["notes"], rep["notes"]


def test_each_file_has_one_run_record_and_its_events(session):
    bag, _ = session
    first, second = scan(bag), scan(bag.parent / "run.1.mcap")
    for res in (first, second):
        assert [n for n, _ in res.metadata].count("dea_twin") == 1
    kinds = [e["kind"] for e in json.loads(first.metadata_record("dea_twin_events")["events"])]
    # pause/resume, reset, a stop and a second activation all in the first file
    for k in ("activate", "pause", "resume", "reset", "stop"):
        assert k in kinds, kinds
    assert kinds.count("activate") == 2 and kinds.count("reset") == 2, kinds
    kinds2 = [e["kind"] for e in json.loads(second.metadata_record("dea_twin_events")["events"])]
    assert kinds2[0] == "activate" and kinds2.count("activate") == 1, kinds2
    assert "pause" in kinds2 and "resume" in kinds2 and kinds2[-1] == "stop", kinds2
    assert second.metadata_record("dea_twin")["first_step"] == "0"
    # the second file's run restarted its step counter
    assert first.metadata_record("dea_twin")["x_file_index"] == "0"
    assert second.metadata_record("dea_twin")["x_file_index"] == "1"


@pytest.fixture(scope="module")
def session_realtime(tmp_path_factory):
    return run_lifecycle_session(tmp_path_factory.mktemp("seg_rt"), lockstep=False)


@pytest.mark.parametrize("name", ["run.mcap", "run.1.mcap"])
def test_real_time_files_replay_bit_for_bit(session_realtime, name):
    bag, w = session_realtime
    assert sorted(p.name for p in bag.parent.glob("*.mcap")) == ["run.1.mcap", "run.mcap"]
    rep = replay(bag.parent / name, "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["messages_compared"] >= 30, rep
