"""Typed, frozen, JSON-serialisable configs."""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import math
import json
import types
import typing
from typing import Any, ClassVar, TypeVar

from .errors import InputError

C = TypeVar("C", bound="FrozenConfig")


def _plain(value: Any) -> Any:
    if isinstance(value, FrozenConfig):
        return value.to_json()
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]  # as JSON reads it back, so a loaded header compares equal
    return value


class FrozenConfig:
    """Mixin for frozen dataclasses of plain values: round-trips through JSON exactly."""

    def to_json(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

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


class Strategy(FrozenConfig, metaclass=abc.ABCMeta):
    """A frozen config with behaviour, one member of a family (a loss, a terminal cost, an estimator).

    A family's root is a subclass without ``kind``; each member sets ``kind``, the tag that tells
    members apart in JSON: ``{"kind": "rate", "margin": 0.02, ...}``. A field typed with the root
    accepts any member, and ``Root.from_json`` builds the member its ``kind`` names.
    """

    kind: ClassVar[str]
    _members: ClassVar[dict[str, type]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "kind" not in cls.__dict__:
            cls._members = {}
            return
        for base in cls.__mro__[1:]:
            if "_members" in base.__dict__ and base is not Strategy:
                base._members[cls.kind] = cls

    @classmethod
    def member(cls, kind: str) -> type:
        """The member of this family that ``kind`` names (a ``KeyError`` for an unknown one)."""
        return cls._members[kind]

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, **super().to_json()}

    @classmethod
    def from_json(cls: type[C], data: dict[str, Any], *, source: str = "config") -> C:
        if not isinstance(data, dict):
            raise InputError(source, None, f"expected a JSON object for {cls.__name__}, got {type(data).__name__}")
        members = cls._members if "kind" not in cls.__dict__ else {cls.kind: cls}  # type: ignore[attr-defined]
        kind = data.get("kind")
        if kind not in members:
            raise InputError(source, "kind", f"expected one of {sorted(members)}, got {kind!r}")
        rest = {k: v for k, v in data.items() if k != "kind"}
        return FrozenConfig.from_json.__func__(members[kind], rest, source=source)  # type: ignore[attr-defined]
