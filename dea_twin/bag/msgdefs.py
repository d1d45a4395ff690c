"""ROS 2 message definitions for MCAP schemas, read from the files the ROS wheels ship.

A ``ros2msg`` schema is what rosbag2 Jazzy's recorder stores for a type (its
``LocalMessageDefinitionSource``, used by ``rosbag2_storage_mcap``), byte for
byte: the installed ``.msg`` file of the type as it is (comments kept), then,
for each complex field type not yet written, a newline, a line of 80 ``=``, a
line ``MSG: <name>`` and that type's file, recursively (depth first). The
dependency names are those spelled in the fields (``std_msgs/Header``,
``builtin_interfaces/Time``; a bare ``KeyValue`` becomes
``diagnostic_msgs/KeyValue``), taken per file in sorted order. Readers such as
Foxglove's ``@foxglove/rosmsg`` resolve a field type by exactly that name.

The RIHS01 type hash comes from the ``.json`` type description the wheel ships
beside each ``.msg``. Nothing here imports rclpy: the share directories are found
through the wheels' installed-file lists, with ``<prefix>/share`` as a fallback.
"""
from __future__ import annotations

import functools
import json
import re
import sys
from importlib import metadata as _md
from pathlib import Path

__all__ = ["MessageDefinitionError", "share_dir", "msg_file", "schema_text", "type_hash",
           "dependencies", "SEPARATOR", "PRIMITIVES"]

SEPARATOR = "=" * 80

PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})

_TYPE_RE = re.compile(r"^([A-Za-z0-9_]+)/(?:msg/)?([A-Za-z0-9_]+)$")


class MessageDefinitionError(LookupError):
    """A message type is unknown or its definition files are missing."""


def _split(type_name: str) -> tuple[str, str]:
    m = _TYPE_RE.match(type_name)
    if not m:
        raise MessageDefinitionError(
            f"`type_name` must look like 'pkg/msg/Type', got {type_name!r}")
    return m.group(1), m.group(2)


@functools.lru_cache(maxsize=None)
def share_dir(package: str) -> Path:
    """The ``share/<package>`` directory installed by the package's ROS wheel."""
    candidates = []
    dist_name = "ros-" + package.replace("_", "-")
    try:
        dist = _md.distribution(dist_name)
        for f in dist.files or ():
            parts = Path(str(f)).parts
            if "share" in parts:
                i = parts.index("share")
                if i + 1 < len(parts) and parts[i + 1] == package:
                    candidates.append(Path(dist.locate_file(Path(*parts[: i + 2]))).resolve())
                    break
    except _md.PackageNotFoundError:
        pass
    candidates.append(Path(sys.prefix) / "share" / package)
    for c in candidates:
        if (c / "msg").is_dir():
            return c
    raise MessageDefinitionError(
        f"no message files for ROS package {package!r} (looked in "
        f"{', '.join(str(c) for c in candidates)}); install the wheel {dist_name!r}")


def msg_file(type_name: str, suffix: str = ".msg") -> Path:
    """Path of the wheel's ``.msg`` (or ``.json``/``.idl``) file for `type_name`."""
    pkg, name = _split(type_name)
    path = share_dir(pkg) / "msg" / f"{name}{suffix}"
    if not path.is_file():
        raise MessageDefinitionError(f"message type {pkg}/msg/{name} not found: no {path}")
    return path


# The field-type pattern of rosbag2's definition source: the first word of a line
# (after blanks), an optional array suffix, then blanks. Comment lines never match.
_FIELD_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+", re.ASCII)

# rosbag2's list (it has no wstring; no recorded type uses one)
_ROSBAG2_PRIMITIVES = frozenset(PRIMITIVES - {"wstring"})


def _field_types(text: str, package: str) -> list[str]:
    """Complex field types of a .msg text, named as rosbag2 names them, sorted, unique."""
    out = set()
    for m in _FIELD_RE.finditer(text):
        t = m.group(1)
        if t in _ROSBAG2_PRIMITIVES:
            continue
        out.add(t if "/" in t else f"{package}/{t}")
    return sorted(out)


def _file_text(type_name: str) -> tuple[str, str]:
    """(package, exact .msg text) of `type_name` ('pkg/Type' or 'pkg/msg/Type')."""
    pkg, _ = _split(type_name)
    return pkg, msg_file(type_name).read_text(encoding="utf-8")


def dependencies(type_name: str) -> list[str]:
    """The dependency names written after `type_name`'s text, in schema order."""
    return [name for name, _ in _walk(type_name)]


def _walk(type_name: str) -> list[tuple[str, str]]:
    seen: set[str] = set()
    out: list[tuple[str, str]] = []

    def visit(t: str, depth: int) -> None:
        if depth <= 0:
            raise MessageDefinitionError(f"definition of {type_name} nests too deeply")
        pkg, text = _file_text(t)
        for dep in _field_types(text, pkg):
            if dep not in seen:
                seen.add(dep)
                out.append((dep, _file_text(dep)[1]))
                visit(dep, depth - 1)

    visit(type_name, 50)
    return out


@functools.lru_cache(maxsize=None)
def schema_text(type_name: str) -> str:
    """The ``ros2msg`` schema text of `type_name`, byte-identical to rosbag2 Jazzy's."""
    pkg, name = _split(type_name)
    parts = [_file_text(f"{pkg}/msg/{name}")[1]]
    for dep, text in _walk(f"{pkg}/msg/{name}"):
        parts.append(f"\n{SEPARATOR}\nMSG: {dep}\n{text}")
    return "".join(parts)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 hash of `type_name` from the wheel's ``.json`` type description."""
    pkg, name = _split(type_name)
    full = f"{pkg}/msg/{name}"
    data = json.loads(msg_file(full, ".json").read_text(encoding="utf-8"))
    for entry in data.get("type_hashes", ()):
        if entry.get("type_name") == full:
            return str(entry["hash_string"])
    raise MessageDefinitionError(f"no type hash for {full} in {msg_file(full, '.json')}")
