"""The node's rules as pure functions (dea_twin.runtime.policy), without ROS."""
from __future__ import annotations

import math

import pytest

from dea_twin.config import resolve
from dea_twin.runtime import policy


@pytest.mark.parametrize("v,limit,neg,want", [
    (1000.0, 5000.0, False, ("accepted", 1000.0)),
    (6000.0, 5000.0, False, ("clamped", 5000.0)),
    (-6000.0, 5000.0, True, ("clamped", -5000.0)),
    (-1.0, 5000.0, False, ("rejected_negative", None)),
    (-1.0, 5000.0, True, ("accepted", -1.0)),
    (math.nan, 5000.0, True, ("rejected_nonfinite", None)),
    (math.inf, 5000.0, False, ("rejected_nonfinite", None)),
])
def test_command_verdicts(v, limit, neg, want):
    assert policy.command_verdict(v, limit, neg) == want


def test_dt_choice_and_whole_nanoseconds():
    rp = resolve("vhb4910")
    assert policy.choose_dt(2.5e-5, rp, 5000.0)[:2] == (2.5e-5, 25_000)
    dt_s, dt_ns, _ = policy.choose_dt(0.0, rp, 5000.0)
    assert dt_ns == round(rp.recommended_dt_s * 1e9) and dt_s == dt_ns * 1e-9
    with pytest.raises(ValueError, match="not a whole number of nanoseconds"):
        policy.whole_ns_dt(1.00000001e-4 + 3e-17)


def test_publish_stride_and_engine_settings():
    assert policy.publish_stride(500.0, 100_000) == 20
    assert policy.publish_stride(1e9, 100_000) == 1
    assert policy.engine_settings({"publish_rate": 100.0, "gent_margin": 0.05, "frame_id": "x"},
                                  100_000) == {"publish_stride": 100, "gent_margin": 0.05}


def test_parameter_change_problems():
    rp = resolve("vhb4910")
    cur = {"voltage_limit": 5000.0, "publish_rate": 500.0}.get
    ok = dict(lifecycle_label="active", configure_time={"preset", "dt"}, dt_ns=100_000,
              params=rp.params)
    assert policy.parameter_change_problem({"publish_rate": 1000.0}, cur, **ok) is None
    assert "only be changed while the node is unconfigured" in policy.parameter_change_problem(
        {"preset": "x"}, cur, **ok)
    assert "faster than one state per step" in policy.parameter_change_problem(
        {"publish_rate": 20_000.0}, cur, **ok)
    assert "stability" in policy.parameter_change_problem({"voltage_limit": 1e7}, cur, **ok)
    assert policy.parameter_change_problem(
        {"dt": 1e-4}, cur, lifecycle_label="unconfigured", configure_time={"dt"}, dt_ns=None) is None


def test_optional_sinks_come_from_one_table(tmp_path, monkeypatch):
    from dea_twin.bag.sink import BagSink
    from dea_twin.runtime import sinks as S
    off = {"record_path": "", "rerun_save": "", "rerun_serve": False, "rerun_spawn": False,
           "foxglove_port": 0}
    said: list[str] = []
    assert S.optional_sinks(off.get, said.append) == ([], []) and said == []
    on = dict(off, record_path=str(tmp_path / "r.mcap"), foxglove_port=8765)

    def broken(v, report, name, info):
        raise ImportError("no foxglove-sdk")
    kinds = tuple(S.SinkKind(k.label, k.parameters, broken) if k.label == "Foxglove server" else k
                  for k in S.OPTIONAL_SINKS)
    monkeypatch.setattr(S, "OPTIONAL_SINKS", kinds)
    recorders, viewers = S.optional_sinks(on.get, said.append, "/dea/dea_twin")
    assert [type(r) for r in recorders] == [BagSink] and viewers == []
    assert said == ["Foxglove server unavailable: no foxglove-sdk"]
    recorders[0].close()


def test_verdicts_of_a_whole_message_are_each_values_verdict():
    import math

    import numpy as np
    from dea_twin.runtime.policy import VERDICTS, command_verdict, command_verdicts
    values = [0.0, 1500.0, -1.0, 6000.0, -6000.0, math.nan, math.inf, -math.inf, 5000.0, -0.0]
    for allow in (False, True):
        codes, passed = command_verdicts(np.array(values), 5000.0, allow)
        for v, c, p in zip(values, codes, passed):
            verdict, want = command_verdict(v, 5000.0, allow)
            assert VERDICTS[c] == verdict, (v, allow)
            assert (math.isnan(p) and want is None) or p == want, (v, allow)
