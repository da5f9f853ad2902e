"""The study's typed results. ``metrics.json`` is :meth:`StudyResult.to_json`, and ``from_json`` is its
schema: it names the first place where a document departs from it (docs/metrics.md)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from .errors import InputError
from .methods import REGISTRY


def _number(doc: dict, key: str, where: str, *, optional: bool = False) -> float | None:
    if key not in doc:
        if optional:
            return None
        raise InputError(where, key, "missing")
    value = doc[key]
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(where, key, f"expected a number, got {value!r}")
    return float(value)


def _object(doc: Any, key: str | None, where: str, kind: type = dict) -> Any:
    value = doc if key is None else doc.get(key) if isinstance(doc, dict) else None
    if not isinstance(value, kind):
        raise InputError(where, key, f"expected {'an object' if kind is dict else 'a list' if kind is list else kind.__name__}")
    return value


@dataclasses.dataclass(frozen=True)
class MethodResult:
    """One controller's evaluation (:class:`~contractlearn.evaluation.Evaluation` summary), with the
    exact rate on data for policies with a metric, the training time and, for baselines, the settings."""

    rmse_mean: float
    rmse_std: float
    stabilized_fraction: float
    converged_error_median: float
    initial_error_median: float
    stabilizing: bool
    diverged_fraction: float
    n_starts: int
    converged_position_error_median: float | None = None
    rho_lt_1_fraction: float | None = None
    rho_median: float | None = None
    rho_max: float | None = None
    #: the fraction of data points where E_Delta[C] < 0 (C averaged over displacements in the lambda-ball)
    EC_neg_fraction: float | None = None
    train_time_s: float | None = None
    config: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def replace(self, **changes: Any) -> "MethodResult":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_json(cls, doc: Any, where: str = "method") -> "MethodResult":
        doc = _object(doc, None, where)
        if not isinstance(doc.get("stabilizing"), bool):
            raise InputError(where, "stabilizing", "expected true or false" if "stabilizing" in doc else "missing")
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name == "stabilizing":
                values[f.name] = doc[f.name]
            elif f.name == "config":
                values[f.name] = doc.get("config")
            else:
                values[f.name] = _number(doc, f.name, where, optional=f.default is None)
        values["n_starts"] = int(values["n_starts"])
        if not 0.0 <= values["stabilized_fraction"] <= 1.0:
            raise InputError(where, "stabilized_fraction", "expected a fraction in [0, 1]")
        return cls(**values)


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A method that was not run, and why (a missing extra, say)."""

    method: str
    reason: str

    @property
    def note(self) -> str:
        return f"{REGISTRY[self.method].label if self.method in REGISTRY else self.method} skipped: {self.reason}"


@dataclasses.dataclass(frozen=True)
class FamilyRow:
    """One model of the graded family: its test MSE and each method evaluated on it."""

    test_mse: float
    methods: dict[str, MethodResult]

    def to_json(self) -> dict[str, Any]:
        return {"test_mse": self.test_mse, "methods": {k: v.to_json() for k, v in self.methods.items()}}

    @classmethod
    def from_json(cls, doc: Any, where: str) -> "FamilyRow":
        doc = _object(doc, None, where)
        methods = _methods(doc.get("methods", {}), f"{where}.methods")
        return cls(_number(doc, "test_mse", where), methods)  # type: ignore[arg-type]


def _methods(doc: Any, where: str) -> dict[str, MethodResult]:
    doc = _object(doc, None, where)
    for name in doc:
        if name not in REGISTRY:
            raise InputError(where, name, f"unknown method; expected one of {sorted(REGISTRY)}")
    return {name: MethodResult.from_json(m, f"{where}.{name}") for name, m in doc.items()}


@dataclasses.dataclass(frozen=True)
class Robustness:
    """Every method under each perturbation scenario (:mod:`contractlearn.scenarios`, on the true
    dynamics), and the tube of each policy with a metric under process noise (:mod:`contractlearn.tube`)."""

    #: scenario name -> what it does to the system, with its size
    scenarios: dict[str, str]
    #: scenario name -> method -> its evaluation under the scenario
    results: dict[str, dict[str, MethodResult]]
    #: method -> :class:`~contractlearn.tube.TubeReport` as JSON
    tubes: dict[str, dict[str, Any]]

    def to_json(self) -> dict[str, Any]:
        return {"scenarios": dict(self.scenarios),
                "results": {s: {m: r.to_json() for m, r in row.items()} for s, row in self.results.items()},
                "tubes": dict(self.tubes)}

    @classmethod
    def from_json(cls, doc: Any, where: str) -> "Robustness":
        doc = _object(doc, None, where)
        scenarios = _object(doc, "scenarios", where)
        results = {s: _methods(row, f"{where}.results.{s}") for s, row in _object(doc, "results", where).items()}
        unknown = sorted(set(results) - set(scenarios))
        if unknown:
            raise InputError(where, "results", f"scenario {unknown[0]!r} has results but no description")
        return cls({str(k): str(v) for k, v in scenarios.items()}, results, dict(_object(doc, "tubes", where)))


@dataclasses.dataclass(frozen=True)
class SystemResult:
    """Everything the study measured on one system."""

    system: str
    settings: dict[str, Any]
    data: dict[str, Any]
    dynamics: dict[str, Any]
    #: u_r as the learned methods saw it (:class:`~contractlearn.equilibrium.EquilibriumEstimate`)
    equilibrium: dict[str, Any]
    criterion: dict[str, Any]
    evaluated_on: str
    has_true_dynamics: bool
    methods: dict[str, MethodResult]
    model_family: list[FamilyRow]
    figures: list[str]
    notes: list[str]
    timings_s: dict[str, float]
    skipped: tuple[Skipped, ...] = ()
    robustness: Robustness | None = None
    #: the claims over this run's starts, contraction against the paper's ablation (:mod:`contractlearn.paired`)
    start_tests: tuple[Any, ...] = ()

    def to_json(self) -> dict[str, Any]:
        doc = {
            "system": self.system, "settings": self.settings, "data": self.data, "dynamics": self.dynamics,
            "equilibrium": self.equilibrium, "criterion": self.criterion, "evaluated_on": self.evaluated_on,
            "has_true_dynamics": self.has_true_dynamics,
            "methods": {k: v.to_json() for k, v in self.methods.items()},
            "model_family": [r.to_json() for r in self.model_family], "figures": list(self.figures),
            "notes": [s.note for s in self.skipped] + list(self.notes), "timings_s": dict(self.timings_s),
        }
        if self.skipped:
            doc["skipped"] = [dataclasses.asdict(s) for s in self.skipped]
        if self.robustness is not None:
            doc["robustness"] = self.robustness.to_json()
        if self.start_tests:
            doc["start_tests"] = [t.to_json() for t in self.start_tests]
        return doc

    @classmethod
    def from_json(cls, doc: Any, where: str = "") -> "SystemResult":
        doc = _object(doc, None, where or "metrics")
        at = lambda key: f"{where}{key}"  # noqa: E731
        if not isinstance(doc.get("system"), str):
            raise InputError(where or "metrics", "system", "expected a string")
        methods = _methods(doc.get("methods"), at("methods"))
        if not methods:
            raise InputError(where or "metrics", "methods", "expected a non-empty object")
        family = [FamilyRow.from_json(r, f"{at('model_family')}[{i}]")
                  for i, r in enumerate(_object(doc, "model_family", where or "metrics", list))]
        skipped = tuple(Skipped(str(s.get("method")), str(s.get("reason"))) for s in doc.get("skipped", [])
                        if isinstance(s, dict))
        notes = [n for n in doc.get("notes", []) if n not in {s.note for s in skipped}]
        timings = _timings(doc, where or "metrics")
        robustness = (Robustness.from_json(doc["robustness"], at("robustness")) if doc.get("robustness") is not None
                      else None)
        from .paired import StartTest

        try:
            start_tests = tuple(StartTest.from_json(t) for t in doc.get("start_tests", []))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(where or "metrics", "start_tests", f"expected the paired tests' records ({exc})") from None
        return cls(doc["system"], dict(doc.get("settings", {})), dict(doc.get("data", {})),
                   dict(doc.get("dynamics", {})), dict(doc.get("equilibrium", {})),
                   _object(doc, "criterion", where or "metrics"),
                   str(doc.get("evaluated_on", "true dynamics, starts drawn from X0")),
                   bool(doc.get("has_true_dynamics", True)), methods, family, list(doc.get("figures", [])), notes,
                   timings, skipped, robustness, start_tests)

    def method(self, name: str) -> MethodResult | None:
        return self.methods.get(name)


def _timings(doc: dict, where: str) -> dict[str, float]:
    t = doc.get("timings_s")
    if not isinstance(t, dict) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in t.values()):
        raise InputError(where, "timings_s", "expected an object of seconds")
    return {k: float(v) for k, v in t.items()}


@dataclasses.dataclass(frozen=True)
class StudyResult:
    """The whole study: one :class:`SystemResult` per system and the total wall time."""

    systems: dict[str, SystemResult]
    timings_s: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        """``{"systems": {...}, "timings_s": ...}``, or for one system its own document, its stages'
        ``timings_s`` joined by the study's (``total``)."""
        if len(self.systems) == 1:
            one = next(iter(self.systems.values()))
            return {**one.to_json(), "timings_s": {**one.timings_s, **self.timings_s}}
        return {"systems": {k: v.to_json() for k, v in self.systems.items()}, "timings_s": dict(self.timings_s)}

    @classmethod
    def from_json(cls, doc: Any, source: str = "metrics.json") -> "StudyResult":
        doc = _object(doc, None, source)
        if "systems" in doc:
            systems = _object(doc, "systems", source)
            if not systems:
                raise InputError(source, "systems", "expected a non-empty object")
            return cls({k: SystemResult.from_json(v, f"systems.{k}.") for k, v in systems.items()},
                       _timings(doc, source))
        one = SystemResult.from_json(doc)
        return cls({one.system: one}, one.timings_s)


def is_finite(v: float | None) -> bool:
    return v is not None and math.isfinite(v)
