"""Checkpoints that carry no code: equinox leaf serialisation plus a JSON header.

A checkpoint ``NAME`` is two files: ``NAME.eqx`` (raw array leaves, written by
``eqx.tree_serialise_leaves``) and ``NAME.json`` (format version, kind, architecture and the system
dimensions). Loading rebuilds the module skeleton from the JSON header and then fills in the leaves,
so nothing in the file is ever executed.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Callable, TypeVar

import equinox as eqx

from ._io import atomic_path, write_json
from .errors import CheckpointError

FORMAT_VERSION = 1
T = TypeVar("T")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, tree: Any, header: dict[str, Any]) -> None:
    """Write ``path.eqx`` and ``path.json`` so that a kill at any instant leaves a consistent pair.

    The header carries the SHA-256 of its ``.eqx``. Order: the new leaves go to a temporary file; the
    new header is written to ``path.next.json``; the leaves are renamed onto ``path.eqx``; the header
    onto ``path.json``. A reader whose ``path.json`` does not match ``path.eqx`` (a kill between the two
    renames) takes ``path.next.json``, which then does.
    """
    path = Path(path)
    eqx_path, next_path = path.with_suffix(".eqx"), path.with_suffix(".next.json")
    with atomic_path(eqx_path) as tmp:
        eqx.tree_serialise_leaves(tmp, tree)
        full = {"format_version": FORMAT_VERSION, **header, "eqx_sha256": _sha256(tmp)}
        write_json(next_path, full)
    write_json(path.with_suffix(".json"), full)
    next_path.unlink(missing_ok=True)


def read_header(path: str | os.PathLike, *, kind: str | None = None) -> dict[str, Any]:
    path = Path(path)
    meta_path = path.with_suffix(".json")
    if not meta_path.exists() or not path.with_suffix(".eqx").exists():
        raise CheckpointError(path, None, "checkpoint not found (expected .json and .eqx files)")
    header = _read_json(meta_path)
    if "eqx_sha256" in header:
        digest = _sha256(path.with_suffix(".eqx"))
        if header["eqx_sha256"] != digest:
            next_path = path.with_suffix(".next.json")
            header = _read_json(next_path) if next_path.exists() else {}
            if header.get("eqx_sha256") != digest:
                raise CheckpointError(path.with_suffix(".eqx"), "eqx_sha256",
                                      f"does not match its header {meta_path.name}: the file is corrupt (changed or cut short)")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(meta_path, "format_version", f"is {version!r}; this version of contractlearn reads {FORMAT_VERSION}")
    if kind is not None and header.get("kind") != kind:
        raise CheckpointError(meta_path, "kind", f"is {header.get('kind')!r}, expected {kind!r}")
    return header


def _read_json(meta_path: Path) -> dict[str, Any]:
    try:
        header = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(meta_path, None, f"corrupt checkpoint header, not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise CheckpointError(meta_path, None, "corrupt checkpoint header, expected a JSON object")
    return header


def load_checkpoint(path: str | os.PathLike, skeleton: T) -> T:
    """Fill ``skeleton`` (a pytree of the right structure) with the leaves stored at ``path.eqx``."""
    path = Path(path).with_suffix(".eqx")
    try:
        return eqx.tree_deserialise_leaves(path, skeleton)
    except Exception as exc:  # the reader raises several types for truncated or mismatched files
        raise CheckpointError(path, None, f"corrupt checkpoint or wrong architecture ({type(exc).__name__}: {exc})") from None


def check_dims(header: dict[str, Any], path, **expected: int) -> None:
    for name, value in expected.items():
        if value is not None and header.get(name) != value:
            raise CheckpointError(Path(path).with_suffix(".json"), name,
                                  f"is {header.get(name)!r}, but the system has {name} = {value}")


def rebuild(path: str | os.PathLike, kind: str, build: Callable[[dict[str, Any]], T], **dims: int) -> tuple[T, dict[str, Any]]:
    """Read the header, check kind and dims, build the skeleton from it and load the leaves."""
    header = read_header(path, kind=kind)
    check_dims(header, path, **dims)
    try:
        skeleton = build(header)
    except Exception as exc:  # an edited header can make the constructors fail in many ways (negative sizes...)
        raise CheckpointError(Path(path).with_suffix(".json"), None,
                              f"header does not describe a valid {kind} ({type(exc).__name__}: {exc})") from None
    return load_checkpoint(path, skeleton), header
