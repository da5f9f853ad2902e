"""The claims across seeds: paired tests with known answers, and the replicated study's files."""

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import stats

from contractlearn.results import FamilyRow, MethodResult, StudyResult, SystemResult
from contractlearn.seed_tests import paired_test, seed_claims


def _m(rmse, stab=1.0, conv=1e-3, std=0.1):
    return MethodResult(rmse_mean=rmse, rmse_std=std, stabilized_fraction=stab, converged_error_median=conv,
                        initial_error_median=1.0, stabilizing=stab >= 0.9, diverged_fraction=0.0, n_starts=256)


def _system(c, nc, family=()):
    return SystemResult("toy", {}, {}, {}, {}, {}, "true dynamics", True,
                        {"contraction": c, "no_contraction": nc}, list(family), [], [], {"total": 1.0})


def test_paired_t_and_wilcoxon_match_their_hand_computations():
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    d = np.array([0.5, 0.6, 0.4, 0.55, 0.45])
    t = paired_test("x", a, a + d)
    assert t.difference == pytest.approx(0.5)
    sd = np.std(d, ddof=1)
    assert t.t_statistic == pytest.approx(0.5 / (sd / math.sqrt(5)))
    assert t.t_p == pytest.approx(2 * stats.t.sf(t.t_statistic, 4))
    half = stats.t.ppf(0.975, 4) * sd / math.sqrt(5)
    assert t.interval == pytest.approx((0.5 - half, 0.5 + half))
    # every difference positive: W = 0, and the exact two-sided p is 2 / 2^5
    assert t.wilcoxon_statistic == 0.0 and t.wilcoxon_p == pytest.approx(2 / 32)
    assert t.verdict == "holds"
    assert paired_test("x", a + d, a).verdict == "does not hold"


def test_noise_is_not_a_finding_and_one_seed_is_not_tested():
    rng = np.random.default_rng(0)
    a = rng.normal(size=5)
    t = paired_test("x", a, a + rng.normal(scale=1e-3, size=5) - 2e-4)
    assert t.verdict.startswith("not distinguishable")
    one = paired_test("x", [1.0], [2.0])
    assert one.verdict.startswith("not tested") and one.t_p is None
    assert json.dumps(one.to_json())  # NaN-free JSON


def test_seed_claims_use_every_seed_and_say_both_fail_where_both_are_na():
    reps = []
    for s in range(5):
        family = [FamilyRow(1e-4, {"contraction": _m(1.0 + 0.01 * s), "no_contraction": _m(1.5 + 0.02 * s)}),
                  FamilyRow(1e-3, {"contraction": _m(9.0, stab=0.1), "no_contraction": _m(8.0 + s, stab=0.2)})]
        reps.append(_system(_m(1.0 + 0.01 * s, conv=1e-3), _m(1.2 + 0.02 * s, conv=1e-2 * (1 + 0.2 * s)), family))
    claims = {t.claim: t for t in seed_claims(reps)}
    rmse = claims["lower tracking RMSE than no contraction"]
    assert rmse.a == pytest.approx([1.0, 1.01, 1.02, 1.03, 1.04]) and rmse.verdict == "holds"
    conv = claims["lower converged error (log10 of the median)"]
    assert conv.difference == pytest.approx(np.mean([1 + math.log10(1 + 0.2 * s) for s in range(5)]))
    assert conv.verdict == "holds"
    assert claims["model 1 of the family: lower RMSE"].verdict == "holds"
    assert claims["model 2 of the family: lower RMSE"].verdict.startswith("both fail")
    # both N/A: the RMSE is no comparison, but the stabilised fractions are compared all the same
    assert claims["model 2 of the family: stabilises more starts"].verdict.startswith("untestable")
    # the primary claim alone at 5%; the other six adjusted together by Holm
    assert rmse.primary and rmse.holm_p is None and not conv.primary
    secondary = [t for t in claims.values() if not t.primary and t.t_p is not None]
    from contractlearn.paired import holm

    assert [t.holm_p for t in secondary] == pytest.approx(holm([t.t_p for t in secondary]))
    assert all(t.holm_p >= t.t_p for t in secondary)
    # five seeds: each method's interquartile mean over seeds, and a bootstrap interval about the mean difference
    assert rmse.iqm_a == pytest.approx(np.mean([1.01, 1.02, 1.03]))
    assert rmse.bootstrap[0] <= rmse.difference <= rmse.bootstrap[1]


def test_holm_adjusts_a_fixed_family_of_p_values():
    """Holm (1979) by hand: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 is 0.02, 0.03, 0.06, 0.04;
    made monotone, 0.02, 0.03, 0.06, 0.06; at most 1."""
    from contractlearn.paired import holm

    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])
    assert holm([0.04]) == pytest.approx([0.04])  # a single test is not adjusted


def test_replicates_are_full_studies_and_their_claims_are_written(tmp_path, monkeypatch):
    import contractlearn.study as study
    from contractlearn.study import StudyConfig, run_replicates

    seen, runs = [], []

    def fake_plan_study(systems, config, out, *, tag, **kwargs):
        seen.append((config.seed, out.name, tag))
        return config.seed

    def fake_run_plans(plans, executor, results, progress_fn=None):
        runs.append(list(plans))
        return [StudyResult({"toy": _system(_m(1.0 + 0.1 * s), _m(2.0 + 0.15 * s))}, {"total": 1.0}) for s in plans]

    import contractlearn.study.replicates as replicates

    monkeypatch.setattr(study, "plan_study", fake_plan_study)
    monkeypatch.setattr(study, "run_plans", fake_run_plans)
    batched = []  # the batch training of the seeds is test_a_batch_of_* above, and the slow test below
    monkeypatch.setattr(replicates, "_train_seeds_together", lambda *args: batched.append(args[3]))
    result = run_replicates(["car"], StudyConfig.smoke(seed=3), tmp_path, 4)
    # each seed is its own study in its own folder, its jobs tagged with the seed, and all four run as one graph
    assert seen == [(s, f"seed_{s}", f"seed {s}: ") for s in (3, 4, 5, 6)]
    assert runs == [[3, 4, 5, 6]]
    assert batched == [(3, 4, 5, 6)]
    doc = json.loads((tmp_path / "seeds.json").read_text())
    assert doc["seeds"] == [3, 4, 5, 6]
    first = doc["claims"]["toy"][0]
    assert first["claim"] == "lower tracking RMSE than no contraction" and first["verdict"] == "holds"
    assert "paired t" in (tmp_path / "report.md").read_text()
    assert result.claims["toy"][0].difference == pytest.approx(np.mean([1.0 + 0.05 * s for s in (3, 4, 5, 6)]))


@pytest.mark.heavy(seconds=45)
def test_a_batch_of_seeds_trains_each_seed_as_it_would_train_alone():
    """train_policies vmaps the training step over seeds: seed k's policy is the policy that
    train_policy gives for seed k on its own model and data, to float32 rounding."""
    import jax

    from contractlearn.contraction import PaperLoss, PolicyConfig, train_policy
    from contractlearn.policy_seeds import train_policies
    from contractlearn.dynamics import LearnedDynamics
    from contractlearn.systems import Car

    system = Car()
    models = [LearnedDynamics(system.n, system.m, width=32, depth=2, key=jax.random.PRNGKey(i)) for i in range(2)]
    states = [np.asarray(system.state_box.sample(jax.random.PRNGKey(10 + i), 300 + 40 * i)) for i in range(2)]
    cfg = PolicyConfig(objective=PaperLoss(), steps=10, log_every=10, batch_size=128, n_starts=8, k=5,
                       policy_width=16, metric_width=16)
    batch = train_policies(system, models, states, cfg, seeds=[3, 4])
    x = np.asarray(system.initial_box.sample(jax.random.PRNGKey(99), 16))
    for k, seed in enumerate((3, 4)):
        alone = train_policy(system, models[k], states[k], cfg.replace(seed=seed))
        assert batch[k].config.seed == seed
        np.testing.assert_allclose(jax.vmap(batch[k].policy)(x), jax.vmap(alone.policy)(x), atol=2e-5)
        np.testing.assert_allclose(jax.vmap(batch[k].metric)(x), jax.vmap(alone.metric)(x), atol=2e-5)
    # and the two seeds did learn different policies
    assert np.abs(np.asarray(jax.vmap(batch[0].policy)(x)) - np.asarray(jax.vmap(batch[1].policy)(x))).max() > 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("batch_policies", [False, True])
def test_replicated_smoke_study_fits_the_seeds_models_together(tmp_path, batch_policies):
    from contractlearn.study import StudyConfig, run_replicates

    cfg = StudyConfig.smoke().replace(baselines=(), family_systems=(), methods=("contraction", "no_contraction"))
    result = run_replicates(["car"], cfg, tmp_path, 2, batch_policies=batch_policies)
    for s in (0, 1):
        folder = tmp_path / f"seed_{s}" / "car"
        # the replicate's study found the batch's model done and kept it
        assert json.loads((folder / "dynamics_0" / "stage.json").read_text())["trained_with_seeds"] == 2
        marker = json.loads((folder / "policy_contraction_0" / "stage.json").read_text())
        # policies train in each replicate's own job unless asked to batch
        assert marker.get("trained_with_seeds") == (2 if batch_policies else None)
        timings = json.loads((tmp_path / f"seed_{s}" / "metrics.json").read_text())["timings_s"]
        # each replicate's own span of the shared graph, not the graph's wall twice
        assert 0 < timings["total"] <= timings["graph"]
        # one job graph: each replicate's timeline holds its own jobs, by their tagged names
        jobs = json.loads((tmp_path / f"seed_{s}" / "timeline.json").read_text())["jobs"]
        assert f"seed {s}: car summary" in jobs and all(k.startswith(f"seed {s}: ") for k in jobs)
    assert [t.claim for t in result.claims["car"]][0] == "lower tracking RMSE than no contraction"


def test_a_batch_of_dynamics_seeds_fits_each_as_alone_early_stopping_included():
    import jax

    from contractlearn.data import Dataset
    from contractlearn.dynamics import DynamicsConfig, fit_dynamics
    from contractlearn.dynamics_seeds import fit_dynamics_seeds

    rng = np.random.default_rng(0)
    a, b = np.array([[1.0, 0.1], [-0.1, 0.95]]), np.array([[0.0], [0.1]])

    def episodes(count):  # a linear system under random inputs, datasets of different sizes
        us = rng.uniform(-1, 1, (count, 30, 1))
        xs = [rng.uniform(-1, 1, (count, 2))]
        for t in range(30):
            xs.append(xs[-1] @ a.T + us[:, t] @ b.T)
        return Dataset.from_episodes(np.stack(xs, 1), us)

    data = [episodes(10), episodes(14)]
    # patience 1 at every 10 steps: the seeds stop early, at different steps
    cfg = DynamicsConfig(steps=300, eval_every=10, width=16, depth=1, patience=1, learning_rate=3e-2)
    batch = fit_dynamics_seeds(data, config=cfg, seeds=[5, 6])
    x, u = rng.uniform(-1, 1, (32, 2)), rng.uniform(-1, 1, (32, 1))
    steps = []
    for k, seed in enumerate((5, 6)):
        alone, report = fit_dynamics(data[k], config=cfg.replace(seed=seed))
        model, rep = batch[k]
        assert (rep.steps_run, rep.best_step) == (report.steps_run, report.best_step)
        np.testing.assert_allclose(jax.vmap(model)(x, u), jax.vmap(alone)(x, u), atol=1e-5)
        assert rep.test_mse == pytest.approx(report.test_mse, rel=1e-4)
        steps.append(rep.steps_run)
    assert min(steps) < 300  # early stopping did happen


def test_the_same_difference_in_every_seed_is_untestable_not_a_finding():
    """Stabilised fractions move in steps of 1/256: five seeds can differ by exactly 1/256 each. With no
    spread, t is not finite and no p-value is shown; the verdict says why."""
    a = np.array([0.5, 0.6, 0.7, 0.8, 0.9])
    t = paired_test("x", a, a + 1 / 256)
    assert t.verdict.startswith("untestable") and t.t_p is None and t.t_statistic is None
    assert t.difference == pytest.approx(1 / 256) and t.interval == pytest.approx((1 / 256, 1 / 256))
    assert paired_test("x", a, a).verdict.startswith("untestable")
    assert json.dumps(t.to_json())


def test_the_report_says_when_a_policy_fails_and_mpc_does_better():
    from contractlearn.report import FALLBACK_BELOW, fallback_text

    def result(c, nc, mpc):
        r = _system(_m(0.5, stab=c), _m(0.5, stab=nc))
        r.methods["mpc"] = _m(0.3, stab=mpc)
        return r

    text = " ".join(fallback_text(result(0.47, 0.0, 0.90)))
    # both policies under 90%, MPC above both: each named with its fraction, and MPC's offered
    assert "contraction (paper loss) 47%" in text and "no contraction (paper's ablation) 0%" in text
    assert "stabilised 90%" in text and "MPCController.for_system" in text
    # without a teacher it offers one; a study that had one is not told to add it
    assert "--teacher-weight" in text
    taught = dataclasses.replace(result(0.47, 0.0, 0.90), settings={"teacher_weight": 10.0})
    assert "--teacher-weight" not in " ".join(fallback_text(taught))
    # a policy at the threshold, or MPC no better, is not reported as failing
    assert fallback_text(result(FALLBACK_BELOW, FALLBACK_BELOW, 1.0)) == []
    assert fallback_text(result(0.5, 0.5, 0.5)) == []
    only = " ".join(fallback_text(result(0.95, 0.2, 0.6)))
    assert "ablation) 20%" in only and "paper loss" not in only
