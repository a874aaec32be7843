"""Settings classes described by one table each (no rclpy).

Each field of a settings dataclass carries its :class:`Setting` in the field's metadata:
the ROS parameter name, what it means, its unit, its range, whether it is read-only.
From that one table come

* reading and writing the flattened ROS parameter names (:meth:`SettingsTable.from_mapping`,
  :meth:`SettingsTable.to_mapping`), with errors that name the parameter;
* the checks of types and ranges (:meth:`SettingsTable.check_table`, called by each
  class's ``__post_init__`` before its rules that involve several fields);
* the nodes' ``ParameterDescriptor`` (``tank_plant.ros.parameters``);
* the test that the packages' YAML files hold exactly these names, within range.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from tank_plant.params import require

T = TypeVar("T", bound="SettingsTable")


@dataclass(frozen=True)
class Setting:
    """One parameter: ``name`` (ROS, flattened with dots), ``description``, ``unit``,
    ``kind`` (float, int, str, bool or list), bounds ``minimum``/``maximum`` (``open_minimum``:
    the minimum itself is excluded), ``choices`` for strings, ``read_only``."""

    name: str
    description: str
    unit: str = ""
    kind: type = float
    minimum: float | None = None
    maximum: float | None = None
    open_minimum: bool = False
    choices: tuple[str, ...] = ()
    read_only: bool = False

    @property
    def text(self) -> str:
        """The description with its unit, as the descriptor shows it."""
        return f"{self.description} [{self.unit}]" if self.unit else self.description

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is not allowed, naming the parameter; None if it is."""
        if self.kind in (int, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                return f"{self.name} must be a finite number, got {value!r}"
            if self.kind is int and int(value) != value:
                return f"{self.name} must be an integer, got {value!r}"
            if self.minimum is not None:
                if self.open_minimum and not value > self.minimum:
                    return f"{self.name} must be > {self.minimum}, got {value}"
                if not value >= self.minimum:
                    return f"{self.name} must be >= {self.minimum}, got {value}"
            if self.maximum is not None and not value <= self.maximum:
                return f"{self.name} must be <= {self.maximum}, got {value}"
        elif self.choices and value not in self.choices:
            return f"{self.name} must be one of {', '.join(self.choices)}, got {value!r}"
        return None


def setting(name: str, description: str, unit: str = "", **options: Any) -> Any:
    """A dataclass field described by :class:`Setting` (``default=`` gives it a default)."""
    default = options.pop("default", dataclasses.MISSING)
    return dataclasses.field(default=default, metadata={"setting": Setting(name, description, unit, **options)})


class SettingsTable:
    """Mixin of a frozen dataclass whose fields are all :func:`setting` fields."""

    @classmethod
    def table(cls) -> dict[str, Setting]:
        """Field name -> its :class:`Setting`, in declaration order."""
        return {f.name: f.metadata["setting"] for f in dataclasses.fields(cls)}

    def check_table(self) -> None:
        """Types and ranges of every field; ValueError naming the first bad parameter."""
        for attr, s in self.table().items():
            reason = s.problem(getattr(self, attr))
            if reason:
                raise ValueError(reason)

    @classmethod
    def from_mapping(cls: type[T], values: Mapping[str, Any], source: str = "parameters") -> T:
        """From flattened ROS parameter names; a mistyped entry, or a missing one without a
        default, names the parameter. A missing one with a default keeps the default."""
        optional = {f.name for f in dataclasses.fields(cls)
                    if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING}
        return cls(**{attr: require(values, s.name, s.kind, source) for attr, s in cls.table().items()
                      if s.name in values or attr not in optional})

    def to_mapping(self) -> dict[str, Any]:
        """The flattened ROS parameter names and values."""
        return {s.name: getattr(self, attr) for attr, s in self.table().items()}

    def replace(self: T, **changes: Any) -> T:
        return dataclasses.replace(self, **changes)
