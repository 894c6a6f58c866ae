"""Message definitions as rosbag2 embeds them (no rclpy).

``full_definition("std_msgs/msg/Header")`` returns the text rosbag2's
``LocalMessageDefinitionSource`` writes into an MCAP schema record with encoding
``ros2msg``: the root ``.msg`` text, then, depth first over the dependencies of each
type (sorted by name, each type once), ``"\\n" + "=" * 80 + "\\nMSG: pkg/Name\\n"`` and
that type's text.  The ``.msg`` files come from ``$AMENT_PREFIX_PATH/share/<pkg>/msg/``.
"""

from __future__ import annotations

import json
import os
import re
from functools import lru_cache
from pathlib import Path

#: rosbag2's regex for field types of .msg definitions ("foo_msgs/Bar" in "foo_msgs/Bar[] bar").
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})
DELIMITER = "=" * 80 + "\n"


class DefinitionNotFound(LookupError):
    """No ``.msg`` file for a type on ``AMENT_PREFIX_PATH``."""


def split_type(msgtype: str) -> tuple[str, str, str]:
    """``"pkg/msg/Name"`` or ``"pkg/Name"`` -> ``(pkg, "msg", Name)``."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ValueError(f"type name {msgtype!r} is not pkg/msg/Name")


def _prefixes() -> list[Path]:
    return [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


@lru_cache(maxsize=None)
def _share_file(package: str, namespace: str, name: str, ext: str) -> Path:
    for prefix in _prefixes():
        path = prefix / "share" / package / namespace / f"{name}{ext}"
        if path.is_file():
            return path
    raise DefinitionNotFound(f"{package}/{namespace}/{name}{ext} not found under AMENT_PREFIX_PATH")


def msg_text(msgtype: str) -> str:
    """The ``.msg`` text of one type, as stored in the package share folder."""
    return _share_file(*split_type(msgtype), ".msg").read_text()


def dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a ``.msg`` text, sorted (rosbag2 keeps a std::set)."""
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if "/" in name else f"{package}/{name}")
    return sorted(deps)


@lru_cache(maxsize=None)
def full_definition(msgtype: str) -> str:
    """The concatenated ``ros2msg`` definition of ``msgtype`` with all its dependencies."""
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise RuntimeError(f"max recursion depth resolving {msgtype}")
        package = split_type(name)[0]
        text = msg_text(name)
        out = text
        for dep in dependencies(text, package):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + DELIMITER + "MSG: " + dep + "\n" + append(dep, depth - 1)
        return out

    return append(msgtype, 50)


@lru_cache(maxsize=None)
def type_hash(msgtype: str) -> str:
    """RIHS01 type hash of ``msgtype`` from its ``.json`` type description ('' if absent)."""
    package, namespace, name = split_type(msgtype)
    try:
        data = json.loads(_share_file(package, namespace, name, ".json").read_text())
    except (DefinitionNotFound, ValueError):
        return ""
    full = f"{package}/{namespace}/{name}"
    for entry in data.get("type_hashes", []):
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""
