"""The ``metrics.json`` schema (documented in docs/metrics.md) and its validator."""

from __future__ import annotations

from typing import Any

METHOD_KEYS = ("rmse_mean", "rmse_std", "stabilized_fraction", "converged_error_median", "initial_error_median", "stabilizing")
METHOD_NAMES = ("contraction", "contraction_rate", "no_contraction", "mpc", "cql")


def validate_metrics(doc: dict[str, Any]) -> None:
    """Raise ``ValueError`` naming the first place where ``doc`` departs from the schema."""
    if "systems" in doc:
        if not isinstance(doc["systems"], dict) or not doc["systems"]:
            raise ValueError("systems: expected a non-empty object")
        for name, sub in doc["systems"].items():
            _system(sub, f"systems.{name}")
        _timings(doc, "")
        return
    _system(doc, "")
    _timings(doc, "")


def _timings(doc, where):
    t = doc.get("timings_s")
    if not isinstance(t, dict) or not all(isinstance(v, (int, float)) for v in t.values()):
        raise ValueError(f"{where}timings_s: expected an object of seconds")


def _method(m, where):
    if not isinstance(m, dict):
        raise ValueError(f"{where}: expected an object")
    for k in METHOD_KEYS:
        if k not in m:
            raise ValueError(f"{where}.{k}: missing")
    if not isinstance(m["stabilizing"], bool):
        raise ValueError(f"{where}.stabilizing: expected true or false")
    for k in METHOD_KEYS[:-1]:
        if not isinstance(m[k], (int, float)):
            raise ValueError(f"{where}.{k}: expected a number")
    if not 0.0 <= m["stabilized_fraction"] <= 1.0:
        raise ValueError(f"{where}.stabilized_fraction: expected a fraction in [0, 1]")


def _system(doc, where):
    if not isinstance(doc.get("system"), str):
        raise ValueError(f"{where}system: expected a string")
    if not isinstance(doc.get("criterion"), dict):
        raise ValueError(f"{where}criterion: expected an object")
    methods = doc.get("methods")
    if not isinstance(methods, dict) or not methods:
        raise ValueError(f"{where}methods: expected a non-empty object")
    for name, m in methods.items():
        if name not in METHOD_NAMES:
            raise ValueError(f"{where}methods.{name}: unknown method; expected one of {METHOD_NAMES}")
        _method(m, f"{where}methods.{name}")
    fam = doc.get("model_family")
    if not isinstance(fam, list):
        raise ValueError(f"{where}model_family: expected a list")
    for i, row in enumerate(fam):
        if not isinstance(row.get("test_mse"), (int, float)):
            raise ValueError(f"{where}model_family[{i}].test_mse: expected a number")
        for name, m in row.get("methods", {}).items():
            _method(m, f"{where}model_family[{i}].methods.{name}")
