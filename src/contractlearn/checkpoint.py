"""Checkpoints that carry no code: equinox leaf serialisation plus a JSON header.

A checkpoint ``NAME`` is two files: ``NAME.eqx`` (raw array leaves, written by
``eqx.tree_serialise_leaves``) and ``NAME.json`` (format version, kind, architecture and the system
dimensions). Loading rebuilds the module skeleton from the JSON header and then fills in the leaves,
so nothing in the file is ever executed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, TypeVar

import equinox as eqx

from ._io import atomic_path, file_sha256, read_json_object, write_json
from .errors import CheckpointError

FORMAT_VERSION = 1
T = TypeVar("T")


def write_hashed(data_path: Path, header_path: Path, write: Callable[[Path], None], header: dict[str, Any],
                 key: str) -> dict[str, Any]:
    """Write a data file and its JSON header (which carries the data's SHA-256 under ``key``) so that a
    kill at any instant leaves a consistent pair.

    Order: the data go to a temporary file; the new header is written to ``*.next.json``; the data are
    renamed onto ``data_path``; the header onto ``header_path``. A reader whose header does not match
    the data (a kill between the two renames) takes ``*.next.json``, which then does
    (:func:`read_hashed`).
    """
    next_path = header_path.with_suffix(".next.json")
    with atomic_path(data_path) as tmp:
        write(tmp)
        full = {**header, key: file_sha256(tmp)}
        write_json(next_path, full)
    write_json(header_path, full)
    next_path.unlink(missing_ok=True)
    return full


def read_hashed(data_path: Path, header_path: Path, key: str) -> dict[str, Any] | None:
    """The header (``header_path`` or its ``.next.json``) whose ``key`` matches the data's SHA-256, or None."""
    digest = file_sha256(data_path) if data_path.exists() else None
    for path in (header_path, header_path.with_suffix(".next.json")):
        try:
            header = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(header, dict) and header.get(key) == digest:
            return header
    return None


def save_checkpoint(path: str | os.PathLike, tree: Any, header: dict[str, Any]) -> None:
    """Write ``path.eqx`` and ``path.json`` (see :func:`write_hashed`); the header carries ``eqx_sha256``."""
    path = Path(path)
    write_hashed(path.with_suffix(".eqx"), path.with_suffix(".json"), lambda tmp: eqx.tree_serialise_leaves(tmp, tree),
                 {"format_version": FORMAT_VERSION, **header}, "eqx_sha256")


def read_header(path: str | os.PathLike, *, kind: str | None = None) -> dict[str, Any]:
    path = Path(path)
    meta_path = path.with_suffix(".json")
    if not meta_path.exists() or not path.with_suffix(".eqx").exists():
        raise CheckpointError(path, None, "checkpoint not found (expected .json and .eqx files)")
    header = _read_json(meta_path)
    if "eqx_sha256" in header:  # checkpoints of format 1 written before the hash have none
        header = read_hashed(path.with_suffix(".eqx"), meta_path, "eqx_sha256")
        if header is None:
            raise CheckpointError(path.with_suffix(".eqx"), "eqx_sha256",
                                  f"does not match its header {meta_path.name}: the file is corrupt (changed or cut short)")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(meta_path, "format_version", f"is {version!r}; this version of contractlearn reads {FORMAT_VERSION}")
    if kind is not None and header.get("kind") != kind:
        raise CheckpointError(meta_path, "kind", f"is {header.get('kind')!r}, expected {kind!r}")
    return header


def _read_json(meta_path: Path) -> dict[str, Any]:
    return read_json_object(meta_path, CheckpointError, "a JSON object (a checkpoint header)")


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
