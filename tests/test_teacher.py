"""The teacher term of policy training and MPC's closed loops as its teacher (contractlearn.teacher)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contractlearn.contraction import NoContraction, PolicyConfig, train_policy
from contractlearn.errors import InputError
from contractlearn.systems import define_system
from contractlearn.teacher import Teacher, mpc_teacher

A, B, K = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]]), np.array([[0.8, 1.2]])


def _linear(x, u):  # in x's dtype: float32 in training, float64 under MPC
    return jnp.asarray(A, x.dtype) @ x + jnp.asarray(B, x.dtype) @ u.astype(x.dtype)


SYSTEM = define_system("di", _linear, discrete=True, state_box=([-2.0, -2.0], [2.0, 2.0]),
                       control_box=([-4.0], [4.0]), x_ref=[0.0, 0.0], u_ref=[0.0], horizon=60)


def _teacher(count=2000):
    xs = np.random.default_rng(0).uniform(-1.0, 1.0, (count, 2))
    return Teacher(xs, -xs @ K.T, 1.0)


def _config(**kw):
    # alpha 0: the ablation's L_tr weighs nothing, so the teacher term is the whole loss
    settings = dict(objective=NoContraction(), alpha=0.0, k=2, n_starts=4, batch_size=64, policy_width=32,
                    learning_rate=3e-3, steps=600, log_every=200)
    return PolicyConfig(**{**settings, **kw})


def test_the_teacher_term_alone_recovers_the_teachers_law():
    states = np.random.default_rng(1).uniform(-1.0, 1.0, (200, 2))
    res = train_policy(SYSTEM, _linear, states, _config(teacher_weight=1.0), teacher=_teacher())
    xs = np.random.default_rng(2).uniform(-1.0, 1.0, (256, 2))
    got = np.asarray(jax.vmap(res.policy)(jnp.asarray(xs, jnp.float32)))
    rms = float(np.sqrt(np.mean((got - (-xs @ K.T)) ** 2)))
    assert rms < 0.02 * 4.0, rms  # within 2% of U's half-width; the law's inputs span about +-2
    assert "L_teacher" in res.log[-1] and res.log[-1]["L_teacher"] < 1e-3


def test_a_teacher_weighted_zero_changes_nothing_to_the_bit():
    states = np.random.default_rng(1).uniform(-1.0, 1.0, (200, 2))
    cfg = _config(steps=40, log_every=20).replace(alpha=1.0)
    alone = train_policy(SYSTEM, _linear, states, cfg)
    taught = train_policy(SYSTEM, _linear, states, cfg, teacher=_teacher())
    for a, b in zip(jax.tree.leaves(eqx.filter(alone.policy, eqx.is_array)),
                    jax.tree.leaves(eqx.filter(taught.policy, eqx.is_array))):
        np.testing.assert_array_equal(a, b)


def test_mpc_teaches_only_the_closed_loops_that_reach_x_ref():
    teacher = mpc_teacher(SYSTEM, _linear, starts=8, horizon=60)
    # MPC stabilises a controllable linear system from every start: every loop teaches, 60 states each
    assert teacher.converged == 1.0 and teacher.states.shape == (8 * 60, 2) and teacher.controls.shape == (480, 1)
    assert np.all(np.abs(teacher.controls) <= 4.0)
    none = mpc_teacher(SYSTEM, _linear, starts=8, horizon=5, keep=1e-9)  # none arrives in 5 steps
    assert none.converged == 0.0 and none.states.shape == (0, 2)


def test_the_studys_teacher_stage_is_mpc_on_the_model_cached_and_part_of_each_policys_key(tmp_path):
    """`reproduce --teacher-weight W`: the teacher is a cached stage of the run folder (MPC from X0 on the
    learned model, here a linear one that MPC stabilises from every start), and a policy trained with it
    has its own stage key, so that a cached policy without a teacher is never taken for one with."""
    from contractlearn.methods import CONTRACTION
    from contractlearn.mpc import MPCConfig
    from contractlearn.study import RunFolder, StudyConfig
    from contractlearn.study.jobs import stage_count
    from contractlearn.study.stages import Context, PolicyStage, TeacherStage

    folder, ctx = RunFolder(tmp_path / "di"), Context(RunFolder(tmp_path / "di"))
    stage = TeacherStage(SYSTEM, _linear, "model-key", MPCConfig(), 0, folder, 0)
    made = stage.get(ctx)
    assert made.converged == 1.0 and made.states.shape == (256 * 60, 2)
    again = TeacherStage(SYSTEM, _linear, "model-key", MPCConfig(), 0, folder, 0)
    assert again.done and not TeacherStage(SYSTEM, _linear, "other-model", MPCConfig(), 0, folder, 0).done
    loaded = again.finished()
    np.testing.assert_array_equal(loaded.states, made.states)
    np.testing.assert_array_equal(loaded.controls, made.controls)
    states = np.zeros((4, 2))
    plain = PolicyStage(SYSTEM, CONTRACTION, PolicyConfig(), _linear, "model-key", states, folder, 0)
    taught = PolicyStage(SYSTEM, CONTRACTION, PolicyConfig(teacher_weight=10.0), _linear, "model-key", states, folder,
                         0, loaded, again.key)
    assert plain.key != taught.key
    # one teacher stage per learned model in the progress bar's count
    cfg = StudyConfig.smoke()
    assert stage_count(SYSTEM, cfg.replace(teacher_weight=10.0)) == stage_count(SYSTEM, cfg) + cfg.family_size_of("di")


def test_the_studys_metric_gamma_and_rate_margin_reach_the_policies_they_name(tmp_path):
    """`reproduce --metric-gamma G --rate-margin M`: G is the bound of every state-dependent metric (not
    the ablation's, which has none, nor the verifiable preset's constant one), M the rate variant's margin
    alone (the verifiable preset keeps its 0.12), and each is part of the policy's stage key."""
    from contractlearn.methods import CONTRACTION, CONTRACTION_RATE, CONTRACTION_VERIFIABLE, NO_CONTRACTION
    from contractlearn.study import RunFolder, StudyConfig
    from contractlearn.study.inputs import PolicyInputs

    both = lambda a, b: {0: a, "verifiable": b}  # noqa: E731  (model 0, and the verifiable model)
    inputs = PolicyInputs(None, "data-key", both(_linear, _linear), both({}, {}), both("model-key", "small-key"),
                          both(SYSTEM, SYSTEM), both(None, None), np.zeros((4, 2)))
    folder = RunFolder(tmp_path / "di")
    base = StudyConfig.smoke().replace(methods=(CONTRACTION.name, CONTRACTION_RATE.name, NO_CONTRACTION.name,
                                                CONTRACTION_VERIFIABLE.name))
    tuned = base.replace(metric_gamma=3.0, rate_margin=0.05)
    stage = lambda method, cfg: inputs.stage(method, 0, cfg, folder)  # noqa: E731
    assert stage(CONTRACTION, tuned).config.gamma == 3.0 and stage(CONTRACTION_RATE, tuned).config.gamma == 3.0
    assert stage(CONTRACTION_RATE, tuned).config.objective.margin == 0.05
    assert stage(CONTRACTION_RATE, base).config.objective.margin == CONTRACTION_RATE.objective.margin == 0.02
    assert stage(NO_CONTRACTION, tuned).config == stage(NO_CONTRACTION, base).config
    verifiable = stage(CONTRACTION_VERIFIABLE, tuned).config
    assert verifiable.gamma == 1.0 and verifiable.objective.margin == 0.12
    # the verifiable preset trains on the verifiable model, six times the study's steps; the others on model 0
    assert stage(CONTRACTION_VERIFIABLE, base).dyn_key == "small-key" and stage(CONTRACTION, base).dyn_key == "model-key"
    assert verifiable.steps == 6 * tuned.policy_steps and stage(CONTRACTION, tuned).config.steps == tuned.policy_steps
    assert stage(CONTRACTION_RATE, tuned).key != stage(CONTRACTION_RATE, base).key
    for bad in ({"metric_gamma": 0.0}, {"rate_margin": 1.0}, {"rate_margin": -0.1}):
        with pytest.raises(InputError, match=next(iter(bad))):
            base.replace(**bad)
