"""Schema texts equal what rosbag2 Jazzy's recorder writes (``LocalMessageDefinitionSource``).

The expected texts are spelled out here from rosbag2's documented behaviour, not produced
by our writer: the type's installed ``.msg`` file unchanged, then for every complex field
type (named as the field spells it, bare names prefixed with the file's package, sorted per
file, depth first, each once) ``"\\n" + 80 "=" + "\\nMSG: <name>\\n" + <its .msg file>``.
rosbag2's own unit test pins the same shape for a two-file type:
``"rosbag2_test_msgdefs/BasicMsg b\\n\\n" + "="*80 + "\\nMSG: rosbag2_test_msgdefs/BasicMsg\\n" +
"float32 c\\n"``. The .msg files are read straight from the wheels' ``share`` folders.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from dea_twin.bag import contract as C, msgdefs
from dea_twin.bag.reader import scan

SEP = "=" * 80


def wheel_msg(pkg: str, name: str) -> str:
    for base in (Path(sys.prefix) / "share", msgdefs.share_dir(pkg).parent):
        p = base / pkg / "msg" / f"{name}.msg"
        if p.is_file():
            return p.read_text(encoding="utf-8")
    raise AssertionError(f"no {pkg}/msg/{name}.msg installed")


def block(name: str) -> str:
    pkg, typ = name.split("/")
    return f"\n{SEP}\nMSG: {name}\n" + wheel_msg(pkg, typ)


TIME = ("# This message communicates ROS Time defined here:\n"
        "# https://design.ros2.org/articles/clock_and_time.html\n"
        "\n"
        "# The seconds component, valid over all int32 values.\n"
        "int32 sec\n"
        "\n"
        "# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds "
        "component. \n"
        "# e.g.\n"
        "# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}\n"
        "# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}\n"
        "uint32 nanosec\n")

# rosgraph_msgs/msg/Clock written out in full, byte for byte
CLOCK = ("# This message communicates the current time.\n"
         "#\n"
         "# For more information, see https://design.ros2.org/articles/clock_and_time.html.\n"
         "builtin_interfaces/Time clock\n"
         "\n"
         f"{SEP}\n"
         "MSG: builtin_interfaces/Time\n" + TIME)

FLOAT64 = ("# This was originally provided as an example message.\n"
           "# It is deprecated as of Foxy\n"
           "# It is recommended to create your own semantically meaningful message.\n"
           "# However if you would like to continue using this please use the equivalent in "
           "example_msgs.\n"
           "\n"
           "float64 data\n")

EXPECTED = {
    "rosgraph_msgs/msg/Clock": CLOCK,
    "std_msgs/msg/Float64": FLOAT64,
    # JointState: its only complex field is `std_msgs/Header header`; Header has Time
    "sensor_msgs/msg/JointState": wheel_msg("sensor_msgs", "JointState")
    + block("std_msgs/Header") + block("builtin_interfaces/Time"),
    # DiagnosticArray: {DiagnosticStatus (bare, so diagnostic_msgs/...), std_msgs/Header}
    # sorted; DiagnosticStatus brings the bare KeyValue first, depth first
    "diagnostic_msgs/msg/DiagnosticArray": wheel_msg("diagnostic_msgs", "DiagnosticArray")
    + block("diagnostic_msgs/DiagnosticStatus") + block("diagnostic_msgs/KeyValue")
    + block("std_msgs/Header") + block("builtin_interfaces/Time"),
    # Float64MultiArray: bare MultiArrayLayout, which has the bare MultiArrayDimension[]
    "std_msgs/msg/Float64MultiArray": wheel_msg("std_msgs", "Float64MultiArray")
    + block("std_msgs/MultiArrayLayout") + block("std_msgs/MultiArrayDimension"),
}


@pytest.mark.parametrize("type_name", sorted(EXPECTED))
def test_schema_text_is_byte_identical_to_rosbag2(type_name):
    assert msgdefs.schema_text(type_name) == EXPECTED[type_name]


def test_the_literal_texts_are_the_installed_files():
    # guards the literal CLOCK/FLOAT64/TIME above against a different wheel version
    assert wheel_msg("builtin_interfaces", "Time") == TIME
    assert wheel_msg("std_msgs", "Float64") == FLOAT64


def test_every_recorded_type_is_covered():
    recorded = {C.COMMAND_TYPE, C.STATE_TYPE, C.DIAGNOSTICS_TYPE, C.APPLIED_TYPE, C.CLOCK_TYPE}
    assert recorded <= set(EXPECTED)


def test_dependency_names_follow_the_fields_spelling():
    assert msgdefs.dependencies("sensor_msgs/msg/JointState") == [
        "std_msgs/Header", "builtin_interfaces/Time"]
    # no `pkg/msg/Type` separator anywhere: Foxglove resolves fields by the spelled name
    for t in EXPECTED:
        names = [ln for ln in msgdefs.schema_text(t).splitlines() if ln.startswith("MSG: ")]
        assert all("/msg/" not in n for n in names), names


def test_field_scan_matches_rosbag2s_pattern_on_edge_cases():
    text = ("# Foo/Bar in a comment is no field\n"
            "  Indented[] a\n"
            "pkg2/Other[<=3] b\n"
            "string<=5 s\n"       # bounded string: rosbag2's pattern skips it (primitive anyway)
            "uint8 K=1\n"
            "Header h\n")
    assert msgdefs._field_types(text, "pkg") == ["pkg/Header", "pkg/Indented", "pkg2/Other"]


@pytest.mark.parametrize("bag", sorted((Path(__file__).parent.parent / "bags").glob("*.mcap")),
                         ids=lambda p: p.name)
def test_sample_bags_carry_the_rosbag2_texts(bag):
    res = scan(bag)
    assert res.channels
    for ch in res.channels.values():
        assert ch.schema_text == msgdefs.schema_text(ch.type_name), (bag.name, ch.topic)
