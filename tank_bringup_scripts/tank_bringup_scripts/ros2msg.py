"""The ``ros2msg`` schema text of a ROS 2 message type, as Foxglove reads it (no rclpy).

The type's own ``.msg`` file, then each message type it depends on, recursively and once,
after a two-line delimiter (80 ``=`` and ``MSG: pkg/Name``): the "complete message
definition" that rosbag2's MCAP storage and ros-foxglove-bridge write. The ``.msg`` files
are those installed with the interface packages: ``share/<pkg>/msg/<Name>.msg`` under a
prefix of ``AMENT_PREFIX_PATH`` or, for the PyPI wheels, under the Python environment's.
"""
from __future__ import annotations

import os
import re
import sys
from functools import lru_cache
from pathlib import Path

DELIMITER = "=" * 80
PRIMITIVE_TYPES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                             "int32", "uint32", "int64", "uint64", "string", "wstring"})
#: The type of a field or constant line: its first word, without an array suffix.
_FIELD_TYPE = re.compile(r"^\s*([A-Za-z0-9_/]+)(?:\[[^\]]*\])?\s+", re.MULTILINE)
_TYPE_NAME = re.compile(r"^([A-Za-z0-9_]+)/(?:msg/)?([A-Za-z0-9_]+)$")


def prefixes() -> list[Path]:
    """Where interface packages are installed: the ament prefixes, then this Python environment's."""
    paths = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [*paths, Path(sys.prefix)]


def _split(type_name: str) -> tuple[str, str]:
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise ValueError(f"not a message type name: {type_name!r} (expected pkg/msg/Name or pkg/Name)")
    return match.group(1), match.group(2)


@lru_cache(maxsize=None)
def message_file_text(type_name: str) -> str:
    """The text of the ``.msg`` file of ``pkg/msg/Name``; FileNotFoundError naming where it looked."""
    package, name = _split(type_name)
    candidates = [prefix / "share" / package / "msg" / f"{name}.msg" for prefix in prefixes()]
    for path in candidates:
        if path.is_file():
            return path.read_text()
    raise FileNotFoundError(f"no .msg file of {type_name}: looked for {', '.join(map(str, candidates))}")


def dependencies(text: str, package: str) -> list[str]:
    """The message types (``pkg/Name``) the fields of ``text`` use, sorted; a bare name is of ``package``."""
    found = set()
    for field_type in _FIELD_TYPE.findall(text):
        base = field_type.split("<=")[0]
        if base in PRIMITIVE_TYPES:
            continue
        found.add(base if "/" in base else f"{package}/{base}")
    return sorted(found)


def schema_text(type_name: str) -> str:
    """The complete ``ros2msg`` definition of ``type_name`` (see the module docstring)."""
    seen: set[str] = set()

    def append(name: str) -> str:
        package, _ = _split(name)
        text = message_file_text(name)
        for dependency in dependencies(text, package):
            if dependency not in seen:
                seen.add(dependency)
                text += f"\n{DELIMITER}\nMSG: {dependency}\n" + append(dependency)
        return text

    return append(type_name)
