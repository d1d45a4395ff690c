"""ROS 2 message definitions for MCAP schemas, read from the files the ROS wheels ship.

A ``ros2msg`` schema is the top-level ``.msg`` text followed by every type it
depends on, each after a separator line of 80 ``=`` and ``MSG: pkg/msg/Type``
(the layout of rosbag2's ``rosbag2_storage_mcap`` and the MCAP ros2 profile).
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


def _field_types(text: str, package: str) -> list[str]:
    """Complex field types referenced by a .msg text, as 'pkg/msg/Type', in order."""
    out = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2 or "=" in tokens[1] or (len(tokens) > 2 and tokens[2].startswith("=")):
            continue  # not a field, or a constant (NAME=VALUE)
        base = re.sub(r"\[.*\]$", "", tokens[0])
        base = re.sub(r"<=\d+$", "", base)
        if base in PRIMITIVES:
            continue
        if "/" in base:
            pkg, name = _split(base)
        elif base == "Header":
            pkg, name = "std_msgs", "Header"
        else:
            pkg, name = package, base
        out.append(f"{pkg}/msg/{name}")
    return out


def dependencies(type_name: str) -> list[str]:
    """All complex types `type_name` depends on, depth-first in order of first use."""
    pkg, name = _split(type_name)
    seen: list[str] = []

    def visit(t: str) -> None:
        p, _ = _split(t)
        for dep in _field_types(msg_file(t).read_text(encoding="utf-8"), p):
            if dep not in seen:
                seen.append(dep)
                visit(dep)

    visit(f"{pkg}/msg/{name}")
    return seen


@functools.lru_cache(maxsize=None)
def schema_text(type_name: str) -> str:
    """The ``ros2msg`` schema text of `type_name` with its dependencies, as rosbag2 writes it."""
    pkg, name = _split(type_name)
    full = f"{pkg}/msg/{name}"
    parts = [msg_file(full).read_text(encoding="utf-8").rstrip("\n") + "\n"]
    for dep in dependencies(full):
        body = msg_file(dep).read_text(encoding="utf-8").rstrip("\n") + "\n"
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{body}")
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
