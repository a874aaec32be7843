"""Read ROS 2 parameter files (``/**: ros__parameters:`` form) without rclpy.

The nodes load the same YAML files with ``--ros-args --params-file FILE``; the pure
core reads them here, so both sides use one set of numbers. Nested keys are
flattened with dots, exactly as ROS 2 names them (``tank.height``).
"""
from __future__ import annotations

import copy
import functools
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

WILDCARD_NODE = "/**"
T = TypeVar("T")


class ParameterFileError(ValueError):
    """A parameter file that cannot be used; the message names file and parameter."""


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten ``{'tank': {'height': 2.0}}`` into ``{'tank.height': 2.0}``."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def read_parameter_file(path: str | os.PathLike[str], node_name: str | None = None) -> dict[str, Any]:
    """Return the flattened parameters of ``path`` that apply to ``node_name``.

    Entries under ``/**`` apply to every node; entries under the node's own name
    (with or without a leading slash or namespace) override them.
    """
    path = Path(path)
    try:
        status = path.stat()
        document = copy.deepcopy(_parsed(path, status.st_mtime_ns, status.st_size))
    except (OSError, yaml.YAMLError) as exc:
        raise ParameterFileError(f"{path}: cannot read parameter file: {exc}") from exc
    if not isinstance(document, Mapping):
        raise ParameterFileError(f"{path}: expected a mapping of node names to 'ros__parameters'")
    merged: dict[str, Any] = {}
    for node_key, section in document.items():
        if not _applies(str(node_key), node_name):
            continue
        if not isinstance(section, Mapping) or "ros__parameters" not in section:
            raise ParameterFileError(f"{path}: node entry '{node_key}' has no 'ros__parameters' mapping")
        merged.update(flatten(section["ros__parameters"] or {}))
    return merged


@functools.lru_cache(maxsize=64)
def _parsed(path: Path, mtime_ns: int, size: int) -> Any:
    """The YAML document of ``path`` as of its modification time and size: parsed once per
    process (a fleet child of 350 tanks read the same files 2 450 times, 6 ms each)."""
    return yaml.safe_load(path.read_text())


def read_parameter_files(paths: Iterable[str | os.PathLike[str]], node_name: str | None = None) -> dict[str, Any]:
    """Merge several parameter files; later files override earlier ones (as ROS does)."""
    merged: dict[str, Any] = {}
    for path in paths:
        merged.update(read_parameter_file(path, node_name))
    return merged


def _applies(node_key: str, node_name: str | None) -> bool:
    if node_key == WILDCARD_NODE:
        return True
    if node_name is None:
        return False
    return node_key.strip("/").split("/")[-1] == node_name.strip("/").split("/")[-1]


def package_config(package: str, filename: str) -> Path:
    """Path of ``config/<filename>`` of a package: its ament share directory when the
    package is installed with colcon, else the source tree next to the module."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:  # ament_index_python is part of every ROS 2 install, but stay usable without it
        get_package_share_directory = None
    if get_package_share_directory is not None:
        try:
            candidate = Path(get_package_share_directory(package)) / "config" / filename
            if candidate.is_file():
                return candidate
        except (PackageNotFoundError, ValueError, KeyError, OSError):
            pass
    module = __import__(package)
    candidate = Path(module.__file__).resolve().parent.parent / "config" / filename
    if not candidate.is_file():
        raise ParameterFileError(f"config/{filename} of package '{package}' not found")
    return candidate


def load_config(build: Callable[[dict[str, Any], str], T], package: str, filename: str,
                paths: Iterable[str | os.PathLike[str]] = ()) -> T:
    """``build(values, source)`` from the merged parameter files ``paths`` (default: the
    package's ``config/<filename>``). Any invalid value raises :class:`ParameterFileError`
    naming the files and the parameter."""
    files = [str(p) for p in paths] or [str(package_config(package, filename))]
    source = ", ".join(files)
    try:
        return build(read_parameter_files(files), source)
    except ParameterFileError:
        raise
    except ValueError as exc:
        raise ParameterFileError(f"{source}: {exc}") from exc


def require(values: Mapping[str, Any], name: str, kind: type = float, source: str = "parameters") -> Any:
    """Fetch ``values[name]`` converted to ``kind``; a missing or mistyped entry raises
    :class:`ParameterFileError` naming the parameter."""
    if name not in values:
        raise ParameterFileError(f"{source}: missing parameter '{name}'")
    value = values[name]
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, kind) and not (kind in (int, float) and isinstance(value, bool)):
        return value
    raise ParameterFileError(f"{source}: parameter '{name}' must be {kind.__name__}, got {value!r}")
