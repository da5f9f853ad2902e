"""Typed, frozen, JSON-serialisable configs."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import json
import types
import typing
from typing import Any, TypeVar

from .errors import InputError

C = TypeVar("C", bound="FrozenConfig")


class FrozenConfig:
    """Mixin for frozen dataclasses of plain values: round-trips through JSON exactly."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_json(cls: type[C], data: dict[str, Any], *, source: str = "config") -> C:
        if not isinstance(data, dict):
            raise InputError(source, None, f"expected a JSON object for {cls.__name__}, got {type(data).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise InputError(source, unknown[0], f"unknown field for {cls.__name__}; known: {sorted(fields)}")
        hints = typing.get_type_hints(cls)
        values = {}
        for name, value in data.items():
            values[name] = _coerce(hints[name], value, source, name)
        return cls(**values)

    def replace(self: C, **changes: Any) -> C:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def digest(self) -> str:
        """A stable hash of the settings, used to key cached stages."""
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:16]


def _coerce(hint: Any, value: Any, source: str, name: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, source, name)
            except InputError:
                continue
        raise InputError(source, name, f"expected {hint}, got {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise InputError(source, name, f"expected a list, got {value!r}")
        (arg, *_) = typing.get_args(hint)
        return tuple(_coerce(arg, v, source, name) for v in value)
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            raise InputError(source, name, f"expected one of {typing.get_args(hint)}, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(source, name, f"expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(source, name, f"expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(source, name, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise InputError(source, name, f"expected a finite number, got {value!r}")
        return float(value)
    if isinstance(hint, type) and issubclass(hint, FrozenConfig):
        if isinstance(value, hint):
            return value
        if not isinstance(value, dict):
            raise InputError(source, name, f"expected a JSON object for {hint.__name__}, got {value!r}")
        return hint.from_json(value, source=f"{source}: {name}")
    if hint is str:
        if not isinstance(value, str):
            raise InputError(source, name, f"expected a string, got {value!r}")
        return value
    return value
