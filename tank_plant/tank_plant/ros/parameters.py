"""Declaring a node's parameters with descriptors, and answering parameter changes."""
from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from tank_plant.model import TankParameters
from tank_plant.table import Setting
from tank_plant.params import package_config, read_parameter_files


def descriptor(spec: Setting, value: Any) -> ParameterDescriptor:
    """The ROS descriptor of a :class:`Setting`: description with unit, read-only, the range
    (rclpy rejects values outside it) and, for choices, the allowed values as text."""
    d = ParameterDescriptor(description=spec.text, read_only=spec.read_only)
    if spec.choices:
        d.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.minimum is None and spec.maximum is None or isinstance(value, bool):
        return d
    lo = -sys.float_info.max if spec.minimum is None else spec.minimum
    hi = sys.float_info.max if spec.maximum is None else spec.maximum
    if isinstance(value, int):
        d.integer_range = [IntegerRange(from_value=int(max(lo, -2**62)), to_value=int(min(hi, 2**62)), step=1)]
    elif isinstance(value, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


def declare_parameters(node: Node, specs: Iterable[Setting], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Declare ``specs`` with their defaults (from the package's YAML files); values
    given with ``--params-file`` or ``-p`` override them. A value of the wrong type or
    out of range fails here, naming the parameter. Returns the values in force."""
    values = {}
    for spec in specs:
        default = defaults[spec.name]
        if isinstance(default, list) and any(isinstance(v, (int, float)) for v in default):
            default = [float(v) for v in default]
        parameter = node.declare_parameter(spec.name, default, descriptor(spec, default))
        values[spec.name] = parameter.value
        if spec.choices and parameter.value not in spec.choices:
            raise ValueError(f"parameter '{spec.name}' must be one of {spec.choices}, got {parameter.value!r}")
    return values


def declare_tank_parameters(node: Node) -> TankParameters:
    """The tank's parameters as every node declares them (read-only: the model is built
    from them at start-up)."""
    defaults = read_parameter_files([package_config("tank_plant", "tank.yaml")])
    values = declare_parameters(node, TankParameters.table().values(), defaults)
    return TankParameters.from_mapping(values, source=f"parameters of {node.get_fully_qualified_name()}")


def check_choices(specs: Iterable[Setting], name: str, value: Any) -> str | None:
    """The reason ``value`` is not allowed for ``name``, or None."""
    for spec in specs:
        if spec.name == name and spec.choices and value not in spec.choices:
            return f"{name} must be one of {', '.join(spec.choices)}, got {value!r}"
    return None


def rejected(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def accepted() -> SetParametersResult:
    return SetParametersResult(successful=True)


