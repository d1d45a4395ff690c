"""The node's parameter table and its pure rules (no ROS)."""
import math

import pytest

from dea_twin.runtime import parameters as P


def test_table_is_complete_and_consistent():
    names = [p.name for p in P.PARAMETERS]
    assert len(names) == len(set(names))
    for p in P.PARAMETERS:
        assert p.description.strip()
        if p.kind == "double":
            assert p.low is not None and p.high is not None and p.low <= p.default <= p.high
        assert p.read_only == (p.applies == "start")
    assert P.BY_NAME["dt"].applies == "configure" and P.BY_NAME["publish_rate"].applies == "live"


@pytest.mark.parametrize("name", [p.name for p in P.PARAMETERS if p.kind == "double"])
def test_integers_for_doubles_are_taken_as_doubles(name):
    spec = P.BY_NAME[name]
    v = P.coerce(name, int(spec.default) if spec.default >= 1 else int(spec.low))
    assert isinstance(v, float)
    P.check(name, v)


def test_check_names_the_parameter_and_the_remedy():
    with pytest.raises(P.ParameterValueError, match=r"`publish_rate` must be a double, got 'x'"):
        P.check("publish_rate", P.coerce("publish_rate", "x"))
    with pytest.raises(P.ParameterValueError, match=r"out of range; use a value in \[0, 0.99\]"):
        P.check("gent_margin", 1.5)
    with pytest.raises(P.ParameterValueError, match="must be finite"):
        P.check("voltage_limit", math.nan)
    with pytest.raises(P.ParameterValueError, match="must be a bool"):
        P.check("lockstep", P.coerce("lockstep", 1))
    with pytest.raises(P.ParameterValueError, match="one of best_effort, reliable"):
        P.check("cmd_reliability", "sometimes")
    assert P.coerce("lockstep", True) is True          # bool stays bool (bool is an int)
    P.check("unknown_parameter", object())             # not ours: rclpy decides


def test_an_undeclared_parameter_is_named_with_the_closest_declared_one():
    declared = [p.name for p in P.PARAMETERS] + ["use_sim_time"]
    assert P.undeclared(["publish_rate", "use_sim_time"], declared) == []
    (w,) = P.undeclared(["publish_rte"], declared)
    assert w == ("parameter `publish_rte` is not a parameter of this node and is ignored; "
                 "did you mean `publish_rate`?")
    (w,) = P.undeclared(["comand_timeout"], declared)
    assert "did you mean `command_timeout`?" in w
    (w,) = P.undeclared(["qqqq"], declared)
    assert "`qqqq`" in w and "msgs_doc/node.md" in w
