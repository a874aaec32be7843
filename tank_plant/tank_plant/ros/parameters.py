"""Declaring a node's parameters with descriptors, and answering parameter changes."""
from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from tank_plant.model import PARAMETER_NAMES, TankParameters
from tank_plant.params import package_config, read_parameter_files


@dataclass(frozen=True)
class ParameterSpec:
    """A parameter: its name, meaning with unit, and constraints checked by rclpy
    (type, ``minimum``..``maximum``, ``read_only``) or by the node (``choices``)."""

    name: str
    description: str
    minimum: float | None = None
    maximum: float | None = None
    read_only: bool = False
    choices: tuple[str, ...] = ()

    def descriptor(self, value: Any) -> ParameterDescriptor:
        d = ParameterDescriptor(description=self.description, read_only=self.read_only)
        if self.choices:
            d.additional_constraints = "one of: " + ", ".join(self.choices)
        if self.minimum is None and self.maximum is None or isinstance(value, bool):
            return d
        lo = -sys.float_info.max if self.minimum is None else self.minimum
        hi = sys.float_info.max if self.maximum is None else self.maximum
        if isinstance(value, int):
            d.integer_range = [IntegerRange(from_value=int(max(lo, -2**62)), to_value=int(min(hi, 2**62)), step=1)]
        elif isinstance(value, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        return d


def declare_parameters(node: Node, specs: Iterable[ParameterSpec], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Declare ``specs`` with their defaults (from the package's YAML files); values
    given with ``--params-file`` or ``-p`` override them. A value of the wrong type or
    out of range fails here, naming the parameter. Returns the values in force."""
    values = {}
    for spec in specs:
        default = defaults[spec.name]
        if isinstance(default, list) and any(isinstance(v, (int, float)) for v in default):
            default = [float(v) for v in default]
        parameter = node.declare_parameter(spec.name, default, spec.descriptor(default))
        values[spec.name] = parameter.value
        if spec.choices and parameter.value not in spec.choices:
            raise ValueError(f"parameter '{spec.name}' must be one of {spec.choices}, got {parameter.value!r}")
    return values


def tank_parameter_specs() -> list[ParameterSpec]:
    """The tank's parameters as every node declares them (read-only: the model is
    built from them at start-up)."""
    text = {
        "k_v": "valve coefficient k_v [m^2.5/s]", "h_max": "tank height h_max [m]",
        "R1": "radius at the top R1 [m]", "R2": "radius at the bottom R2 [m]",
        "q_min": "lower inlet flow bound q_min [m^3/s]", "q_max": "upper inlet flow bound q_max [m^3/s]",
        "h_L": "linearisation level h_L [m] (q_L = k_v*sqrt(h_L))", "T_s": "sample time T_s [s]",
    }
    return [ParameterSpec(name, text[field], minimum=0.0, read_only=True) for field, name in PARAMETER_NAMES.items()]


def declare_tank_parameters(node: Node) -> TankParameters:
    defaults = read_parameter_files([package_config("tank_plant", "tank.yaml")])
    values = declare_parameters(node, tank_parameter_specs(), defaults)
    return TankParameters.from_mapping(values, source=f"parameters of {node.get_fully_qualified_name()}")


def check_choices(specs: Iterable[ParameterSpec], name: str, value: Any) -> str | None:
    """The reason ``value`` is not allowed for ``name``, or None."""
    for spec in specs:
        if spec.name == name and spec.choices and value not in spec.choices:
            return f"{name} must be one of {', '.join(spec.choices)}, got {value!r}"
    return None


def rejected(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def accepted() -> SetParametersResult:
    return SetParametersResult(successful=True)


