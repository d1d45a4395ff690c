"""The ROS-free rules of the ros2_control interfaces (:mod:`dea_twin.runtime.joints`).

``joint_commands`` matching (names in any order, a subset, unknown names, refusals) and
the ``joint_commands`` status.
"""
from __future__ import annotations

from dea_twin.runtime import diagnostics as diag
from dea_twin.runtime.joints import (JOINT_COUNTERS, JointCommand, joint_commands_status,
                                     joint_names_for, match_command)
from dea_twin.runtime.parameters import BY_NAME

JOINTS = ("left", "mid", "right")


def test_joint_names_are_the_actuators_or_the_single_twins_joint():
    assert joint_names_for(JOINTS, "dea") == JOINTS
    assert joint_names_for((), "dea") == ("dea",)
    assert BY_NAME["joint_name"].default == "dea" and BY_NAME["joint_name"].read_only


def test_a_subset_in_any_order_targets_only_the_named_joints():
    cmd = match_command(["right", "left"], [2500.0, 1500.0], JOINTS)
    assert cmd == JointCommand(targets=((2, 2500.0), (0, 1500.0)))


def test_unknown_names_are_refused_and_the_rest_applies():
    cmd = match_command(["elbow", "mid", "wrist"], [1.0, 3000.0, 2.0], JOINTS)
    assert cmd.targets == ((1, 3000.0),) and cmd.unknown == ("elbow", "wrist")
    assert cmd.refused is None
    only_unknown = match_command(["elbow"], [1.0], JOINTS)
    assert only_unknown.targets == () and only_unknown.unknown == ("elbow",)


def test_messages_without_one_effort_per_name_are_refused_whole():
    short = match_command(["left", "mid"], [1.0], JOINTS)
    assert short.targets == () and "`effort` has 1 value(s) for 2 name(s)" in short.refused
    position = match_command(["left"], [], JOINTS, positions=1)
    assert "the voltages go in `effort`" in position.refused
    twice = match_command(["left", "left"], [1.0, 2.0], JOINTS)
    assert twice.targets == () and twice.refused == "joint `left` is named twice"
    assert match_command([], [], JOINTS) == JointCommand()


def test_the_values_are_passed_on_as_given():
    # NaN, negative, too large: judged later like any voltage command, not here
    cmd = match_command(["left", "mid", "right"], [float("nan"), -5.0, 1e9], JOINTS)
    assert [i for i, _ in cmd.targets] == [0, 1, 2]
    assert cmd.targets[1][1] == -5.0 and cmd.targets[2][1] == 1e9


def test_joint_commands_status_levels():
    zero = dict.fromkeys(JOINT_COUNTERS, 0)
    ok = joint_commands_status("n: joint_commands", "hw", joints=JOINTS, totals=zero, period=zero)
    assert ok.level == diag.OK and dict(ok.values)["joints"] == "left, mid, right"
    unk = joint_commands_status("n: joint_commands", "hw", joints=JOINTS,
                                totals=dict(zero, messages=1, unknown_names=2),
                                period=dict(zero, unknown_names=2), last_unknown=("a", "b"))
    assert unk.level == diag.WARN and "a, b" in unk.message
    assert dict(unk.values)["unknown_names"] == "2"
    bad = joint_commands_status("n: joint_commands", "hw", joints=JOINTS,
                                totals=dict(zero, refused=1), period=dict(zero, refused=1),
                                last_refusal="joint `left` is named twice")
    assert bad.level == diag.WARN and "named twice" in bad.message
