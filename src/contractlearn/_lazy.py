"""Public names that load their module on first use (PEP 562), so that a package imports cheaply."""

from __future__ import annotations

import importlib
from typing import Any, Callable


def lazy_getattr(package: str, api: dict[str, str], namespace: dict[str, Any]) -> Callable[[str], Any]:
    """The ``__getattr__`` of ``package``: each name of ``api`` is taken from its module (relative to the
    package) when first asked for, and kept in ``namespace`` so that the next access is plain."""
    def __getattr__(name: str) -> Any:
        if name in api:
            value = getattr(importlib.import_module(f".{api[name]}", package), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")
    return __getattr__
