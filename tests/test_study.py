import dataclasses
import json

import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn.errors import InputError
from contractlearn.results import FamilyRow, MethodResult, StudyResult, SystemResult
from contractlearn.study import RunFolder, StudyConfig, run_study
from metrics_util import strip_times


@pytest.mark.heavy(seconds=300)
def test_smoke_study_writes_valid_metrics_and_caches(tmp_path):
    """A smoke study (every stage: iLQR data, the family, three policies, MPC, CQL, a scenario): its
    metrics.json is the typed result's document, and a rerun with nothing changed comes from the cache. That a run
    from scratch gives the same metrics apart from wall times is checked with `-m slow` (the quick study
    twice, below, and test_ray.py), a whole study more than CI's time allows; each stage's own rerun
    is bit for bit in the suite (the data, dynamics, policy and CQL resume tests)."""
    first_run = tmp_path / "a"
    # the car: a drone study once stopped making progress inside XLA on this CPU (see the notes)
    # one scenario (noise, which has the tube): each scenario's effect is test_robustness.py's
    # and the verifiable policy, verified on both closed loops in a small search (`reproduce --verify`)
    smoke = StudyConfig.smoke()
    config = smoke.replace(family_systems=("car",), scenarios=("noise",),
                           methods=smoke.methods + ("contraction_verifiable",), verify_boxes=64)
    run_study(["car"], config, first_run)
    doc = json.loads((first_run / "metrics.json").read_text())
    result = StudyResult.from_json(doc)  # the schema
    assert result.to_json() == doc  # and metrics.json is exactly its document
    assert len(doc["model_family"]) == 2
    assert (first_run / "report.md").exists()
    figures = sorted(p.name for p in (first_run / "figures").iterdir())
    assert "car_error_vs_time.png" in figures and "car_rmse_vs_model_error.png" in figures
    assert "car_robustness.png" in figures
    # every method under the scenario, and the tube of the policies with a metric
    rb = result.systems["car"].robustness
    assert list(rb.results) == ["noise"] and all(set(r) == set(doc["methods"]) for r in rb.results.values())
    assert set(rb.tubes) == {"contraction", "contraction_rate", "contraction_verifiable"}
    assert "### Robustness" in (first_run / "report.md").read_text()
    # one of the paper's systems: its contraction policies train on the paper's L_tr, and the report says so
    assert json.loads((first_run / "car" / "policy_contraction_0" / "policy.json").read_text())["config"]["tracking"] == "final"
    assert "by its final error after k steps (the paper's)" in (first_run / "report.md").read_text()
    # the verifiable preset trains with its own networks, at the study's sizes but six times its steps
    verifiable = json.loads((first_run / "car" / "policy_contraction_verifiable_0" / "policy.json").read_text())["config"]
    assert (verifiable["metric_constant"], verifiable["policy_width"], verifiable["policy_depth"],
            verifiable["steps"]) == (True, 64, 1, 6 * smoke.policy_steps)
    assert verifiable["objective"]["margin"] == 0.12
    # on the verifiable learned model, fitted beside model 0 with its settings but its own network and
    # four times its steps; the policy's header names it, and verify and certify find it there
    header = json.loads((first_run / "car" / "policy_contraction_verifiable_0" / "policy.json").read_text())
    assert header["model"] == "verifiable" == RunFolder(first_run / "car").model_of("contraction_verifiable")
    fitted = json.loads((first_run / "car" / "dynamics_verifiable" / "dynamics.json").read_text())["config"]
    base = json.loads((first_run / "car" / "dynamics_0" / "dynamics.json").read_text())["config"]
    assert (fitted["width"], fitted["depth"], fitted["steps"]) == (32, 2, 4 * base["steps"])
    assert {k: v for k, v in fitted.items() if k not in ("width", "depth", "steps", "weight_decay")} == \
        {k: v for k, v in base.items() if k not in ("width", "depth", "steps", "weight_decay")}
    assert RunFolder(first_run / "car").model_of("contraction") == 0
    # its verifications are in the folder's verification.json, and the report's rows are theirs
    entries = json.loads((first_run / "car" / "verification.json").read_text())
    assert set(entries) == {"contraction_verifiable/learned", "contraction_verifiable/true"}
    x0 = json.loads((first_run / "car" / "system.json").read_text())["card"]
    assert all(e["region_low"] == pytest.approx(x0["initial_box"]["low"]) for e in entries.values())
    report = (first_run / "report.md").read_text()
    for key, e in entries.items():
        row = next(line for line in report.splitlines() if line.startswith(f"| {key} |"))
        assert f"| {e['x0_verified_fraction']:.2%} | {e['falsified_fraction']:.2%} |" in row

    def markers(pattern):
        return {p: p.stat().st_mtime_ns for p in first_run.glob(pattern)}

    evaluations = {**markers("car/*/evaluation/stage.json"), **markers("car/mpc_*/stage.json")}
    verifications = markers("car/policy_contraction_verifiable_0/verification_*/stage.json")
    assert len(verifications) == 2
    # every policy, the in-family ones on model 2 too, both MPC models, BC and CQL (when installed) were
    # evaluated once
    offline = [m for m in ("bc", "cql") if m in doc["methods"]]
    assert len(evaluations) == len(config.methods) + 2 + 2 + len(offline)
    assert len(list(first_run.glob("car/*/scenarios/*/stage.json"))) == len(doc["methods"])
    assert offline == ["bc", "cql"] or any("skipped" in n for n in doc["notes"])
    # nothing changed: every stage (data, models, policies, evaluations, scenarios) comes from the cache,
    # so none of their stage records is written again
    stages = markers("car/**/stage.json")
    assert set(evaluations) | set(verifications) <= set(stages) and len(stages) > len(evaluations)
    run_study(["car"], config, first_run)
    again = json.loads((first_run / "metrics.json").read_text())
    assert again["methods"] == doc["methods"] and again["model_family"] == doc["model_family"]
    assert markers("car/**/stage.json") == stages


def test_schema_rejects_missing_keys_and_unknown_methods():
    method = {"rmse_mean": 1.0, "rmse_std": 0.1, "stabilized_fraction": 1.0, "converged_error_median": 0.01,
              "initial_error_median": 1.0, "stabilizing": True, "diverged_fraction": 0.0, "n_starts": 8}
    doc = {"system": "car", "criterion": {}, "timings_s": {}, "model_family": [], "methods": {"contraction": method}}
    assert StudyResult.from_json(doc).systems["car"].methods["contraction"].n_starts == 8
    with pytest.raises(InputError, match="methods.contraction: field 'rmse_std': missing"):
        StudyResult.from_json({**doc, "methods": {"contraction": {k: v for k, v in method.items() if k != "rmse_std"}}})
    with pytest.raises(InputError, match="field 'mcp': unknown method"):
        StudyResult.from_json({**doc, "methods": {"mcp": method}})
    with pytest.raises(InputError, match="stabilized_fraction"):
        StudyResult.from_json({**doc, "methods": {"contraction": {**method, "stabilized_fraction": 1.5}}})


@pytest.mark.slow
def test_quick_study_is_deterministic(tmp_path):
    """The quick study (`reproduce --quick`), twice: about 8 minutes, so run with `pytest -m slow`."""
    import subprocess
    import sys

    for name in ("a", "b"):
        subprocess.run([sys.executable, "-c", "from contractlearn.cli import main; main()", "reproduce", "--system",
                        "car", "--quick", "--out", str(tmp_path / name)], check=True, capture_output=True)
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert strip_times(a) == strip_times(b)


def test_study_config_refuses_unknown_methods_and_needs_the_contraction_policy():
    with pytest.raises(InputError, match="methods"):
        StudyConfig(methods=("contraction", "lqr"))
    with pytest.raises(InputError, match="including 'contraction'"):
        StudyConfig(methods=("no_contraction",))
    # a misspelt baseline is an error, not a study without it
    with pytest.raises(InputError, match="baselines"):
        StudyConfig(baselines=("mcp",))
    # a verification budget names the policy it verifies
    with pytest.raises(InputError, match="verify_boxes.*contraction_verifiable"):
        StudyConfig(verify_boxes=100)
    assert StudyConfig(verify_boxes=100, methods=("contraction", "contraction_verifiable")).verify_boxes == 100


def test_a_study_verification_at_the_default_boxes_is_verify_s_default_and_smaller_ones_keep_its_proportions():
    from contractlearn.study.verification import verify_config
    from contractlearn.verify import VerifyConfig

    assert verify_config(VerifyConfig().boxes) == VerifyConfig()
    small = verify_config(20_000)
    assert (small.boxes, small.centred_boxes, small.x0_ball_boxes, small.lyapunov_cells) == (20_000, 102, 1638, 6000)
    assert verify_config(10).centred_boxes == 64 and verify_config(10).lyapunov_cells == 1024
    # above verify's boxes the other searches keep its defaults: the study's million is `verify --boxes 1000000`
    assert verify_config(1_000_000) == VerifyConfig().replace(boxes=1_000_000)


def test_the_true_loop_gets_a_fifth_of_the_learned_loops_boxes_as_verifys_defaults_have_it():
    from contractlearn.study.verification import loop_boxes
    from contractlearn.verify.verify import DEFAULT_BOXES

    assert loop_boxes(DEFAULT_BOXES["learned"], "true") == DEFAULT_BOXES["true"] == 200_000
    assert loop_boxes(2500, "learned") == 2500 and loop_boxes(2500, "true") == 500
    assert loop_boxes(100, "true") == 64  # a search of at least one batch


def test_a_reduced_study_says_so_in_its_report():
    from contractlearn.report import _budget_note

    assert _budget_note(StudyConfig()) == []
    assert _budget_note(StudyConfig(seed=3)) == []  # another seed is not a smaller budget
    note = " ".join(_budget_note(StudyConfig.quick()))
    assert "policy_steps 200 (full study: 2000)" in note and "cql_steps 20 (full study: 5000)" in note
    assert "baselines ['mpc', 'bc'] (full study: ['mpc', 'bc', 'cql'])" in note and "bc_steps 500 (full study: 5000)" in note
    assert "policy_batch 256 (full study: 1024)" in note  # a default left to the training config, shown
    assert "methods ['contraction', 'no_contraction']" in note


def _method(rmse, std, ok, n=256):
    return MethodResult(rmse_mean=rmse, rmse_std=std, stabilized_fraction=1.0 if ok else 0.0,
                        converged_error_median=0.01, initial_error_median=1.0, stabilizing=ok, diverged_fraction=0.0,
                        n_starts=n)


def _system_result(methods, family=()):
    return SystemResult(system="car", settings={}, data={}, dynamics={}, equilibrium={}, criterion={},
                        evaluated_on="true dynamics", has_true_dynamics=True, methods=methods,
                        model_family=list(family), figures=[], notes=[], timings_s={})


def test_one_seed_gives_paired_statistics_over_its_starts_and_no_verdict():
    """A one-seed report states what these two trained policies did from the same starts, with the
    paired test of each claim, and never "holds": one training run is no evidence about the method."""
    from contractlearn.paired import start_claims
    from contractlearn.report import claims

    rng = np.random.default_rng(0)
    error_a = np.abs(rng.standard_t(3, (256, 101))) * np.linspace(1.0, 0.01, 101)
    curves_a = {"error": error_a, "initial": error_a[:, 0], "converged": error_a[:, -10:].mean(axis=1)}
    # the ablation: the same starts, every error 20% larger, so every start is worse and equally spread x1.2
    curves_b = {k: 1.2 * v for k, v in curves_a.items()}
    tests = start_claims(curves_a, curves_b, ratio=0.1, seed=0)
    by = {t.claim: t for t in tests}
    rmse = by["lower tracking RMSE than no contraction"]
    assert rmse.test == "Wilcoxon signed-rank" and rmse.statistic == 0.0 and rmse.p < 1e-30  # b - a > 0 at every start
    assert by["lower converged error"].effect.startswith(f"median(b - a) = {np.log10(1.2):.3g}")
    var = by["lower variance over starts (RMSE std)"]
    assert var.effect == "std b / std a = 1.2" and var.statistic == pytest.approx(np.log(1.2)) and var.p < 0.01
    stab = by["stabilises more starts"]
    assert stab.p is None and "only a 0, only b 0" in stab.effect  # scaling both keeps each start's verdict
    result = dataclasses.replace(_system_result({"contraction": _method(1.0, 0.4, True),
                                                 "no_contraction": _method(1.2, 0.48, True)}), start_tests=tuple(tests))
    text = dict(claims(result))
    assert "Wilcoxon signed-rank 0, p = " in text["lower tracking RMSE than no contraction"]
    assert not any("holds" in v for v in text.values())
    assert StudyResult.from_json(StudyResult({"car": result}, {}).to_json()).systems["car"].start_tests == tuple(tests)

    # a family where contraction fails on model 4 and the ablation still stabilises there: the facts, no verdict
    fam = [FamilyRow(10.0 ** -k, {"contraction": _method(1.3, 0.4, a), "no_contraction": _method(1.3, 0.4, b)})
           for k, (a, b) in enumerate([(True, True), (True, True), (True, True), (False, True), (False, False)])]
    text = dict(claims(_system_result({"contraction": _method(1.0, 0.4, True),
                                       "no_contraction": _method(1.0, 0.4, True)}, fam)))
    assert text["degrades gracefully with model error"].startswith("still stabilising up to model 3 of 5 against 4")
    assert "only the ablation on [4]" in text["N/A pattern: contraction stabilises where the ablation does not"]


def test_a_stage_being_redone_has_no_marker_until_it_is_done(tmp_path):
    from contractlearn.study.stages import Context, Stage

    class Probe(Stage):
        def __init__(self, key, info):
            self.folder, self.label, self._key, self.info, self.runs = tmp_path, "probe", key, info, 0

        @property
        def key(self):
            return self._key

        def run(self):
            self.runs += 1
            # mid-run, no marker vouches for the half-rewritten folder (a kill here is harmless)
            assert not (tmp_path / "stage.json").exists()
            return "ran", self.info

        def load(self, info):
            return ("loaded", info["train_time_s"])

    first = Probe("key-1", {"train_time_s": 1.5})
    assert first.get(Context(None)) == "ran" and first.runs == 1
    again = Probe("key-1", {"train_time_s": 9.9})
    assert again.get(Context(None)) == ("loaded", 1.5) and again.runs == 0
    redo = Probe("key-2", {"train_time_s": 2.5})
    assert redo.get(Context(None)) == "ran" and redo.runs == 1
    assert Probe("key-2", {}).get(Context(None)) == ("loaded", 2.5)
    forced = Probe("key-2", {"train_time_s": 3.5})
    assert forced.get(Context(None, force=True)) == "ran"
