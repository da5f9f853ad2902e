import json
import time

import pytest

import contractlearn  # noqa: F401
from contractlearn.schema import validate_metrics
from contractlearn.study import StudyConfig, run_study


def test_smoke_study_writes_valid_metrics_and_caches(tmp_path):
    t0 = time.perf_counter()
    # the car: a drone study once stopped making progress inside XLA on this CPU (see the notes)
    config = StudyConfig.smoke().replace(family_systems=("car",))
    run_study(["car"], config, tmp_path)
    first = time.perf_counter() - t0
    doc = json.loads((tmp_path / "metrics.json").read_text())
    validate_metrics(doc)
    assert len(doc["model_family"]) == 2
    assert (tmp_path / "report.md").exists()
    figures = sorted(p.name for p in (tmp_path / "figures").iterdir())
    assert "car_error_vs_time.png" in figures and "car_rmse_vs_model_error.png" in figures
    # nothing changed: every stage comes from the cache
    t0 = time.perf_counter()
    run_study(["car"], config, tmp_path)
    assert time.perf_counter() - t0 < first
    again = json.loads((tmp_path / "metrics.json").read_text())
    assert again["methods"] == doc["methods"]


def test_schema_rejects_missing_keys():
    with pytest.raises(ValueError, match="methods.contraction.rmse_std"):
        validate_metrics({"system": "car", "criterion": {}, "timings_s": {},
                          "model_family": [], "methods": {"contraction": {"rmse_mean": 1.0}}})
