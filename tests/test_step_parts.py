"""The policy-training step as two programs at once (contractlearn.step_parts) against the one
scanned program: the parts sum to the loss, and training either way gives the same networks."""
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contractlearn.dynamics import DTYPE
from contractlearn.teacher import Teacher
from test_contraction import A_DI, B_DI, _double_integrator_batch, _DoubleIntegrator, _LinearModel


@pytest.mark.parametrize("kind", ["paper", "ratio"])
def test_the_tracking_part_and_the_penalty_part_sum_to_the_loss(kind):
    from contractlearn.contraction import PaperLoss, RatioLoss
    from contractlearn.policy_training import PolicyConfig, policy_losses

    b = _double_integrator_batch(3)
    cfg = PolicyConfig(objective=PaperLoss() if kind == "paper" else RatioLoss(margin=0.3), k=4, alpha=0.7)
    args = ((b.policy, b.metric), b.model, b.scaling, b.z_ref, b.xs, b.xs[:6], b.dz, cfg)
    whole, info = policy_losses(*args)
    tracking, info_t = policy_losses(*args, part="tracking")
    penalty, info_p = policy_losses(*args, part="penalty")
    assert float(tracking) == pytest.approx(0.7 * float(info["L_tr"]), rel=1e-6)
    assert float(penalty) != 0.0 and float(tracking) != 0.0  # both parts carry weight, so the sum is tested
    assert float(tracking + penalty) == pytest.approx(float(whole), rel=1e-6)
    assert {**info_t, **info_p}.keys() == info.keys() and "L_tr" not in info_p
    for key in info:
        assert float({**info_t, **info_p}[key]) == pytest.approx(float(info[key]), rel=1e-6)


def test_only_losses_that_split_get_a_plan():
    from contractlearn.contraction import NoContraction, PaperLoss, RateLoss, TrackingOnly
    from contractlearn.policy_training import PolicyConfig
    from contractlearn.step_parts import part_plan

    assert [p[0] for p in part_plan(PolicyConfig(objective=PaperLoss()))] == ["tracking", "penalty"]
    halves = part_plan(PolicyConfig(objective=NoContraction(), n_starts=8))
    assert [(p[1].start, p[1].stop, p[2]) for p in halves] == [(0, 4, 0.5), (4, None, 0.5)]
    assert part_plan(PolicyConfig(objective=TrackingOnly(), n_starts=7)) is None
    assert part_plan(PolicyConfig(objective=RateLoss())) is None


@pytest.mark.parametrize("kind", ["paper", "no_contraction", "tracking", "paper_teacher"])
def test_two_programs_at_once_train_the_networks_of_one_scanned_program(kind):
    """The same batches, the same loss and the same updates: after 60 steps the policy's (and metric's)
    weights and every logged loss agree to float32 rounding."""
    from contractlearn.contraction import NoContraction, PaperLoss, PolicyConfig, TrackingOnly, train_policy

    system = _DoubleIntegrator()
    model = _LinearModel(jnp.asarray(A_DI, DTYPE), jnp.asarray(B_DI, DTYPE))
    xs = np.asarray(jax.random.uniform(jax.random.PRNGKey(0), (256, 2), DTYPE, -1.5, 1.5))
    objective = {"no_contraction": NoContraction(), "tracking": TrackingOnly(horizon=6)}.get(kind, PaperLoss())
    cfg = PolicyConfig(objective=objective, steps=60, batch_size=64, k=5, n_starts=8, policy_width=16,
                       metric_width=16, log_every=20, teacher_weight=0.5 if kind == "paper_teacher" else 0.0)
    teacher = Teacher(xs[:32], -xs[:32] @ np.array([[0.5, 0.8]]).T, 1.0) if kind == "paper_teacher" else None
    one = train_policy(system, model, xs, cfg, concurrent=False, teacher=teacher)
    two = train_policy(system, model, xs, cfg, concurrent=True, teacher=teacher)
    leaves = lambda r: jax.tree.leaves(eqx.filter((r.policy, r.metric), eqx.is_array))  # noqa: E731
    start = train_policy(system, model, xs, cfg.replace(steps=0), concurrent=False)
    assert any(not np.allclose(a, b) for a, b in zip(leaves(one), leaves(start)))  # training moved them
    for a, b in zip(leaves(one), leaves(two)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert [e.keys() for e in one.log] == [e.keys() for e in two.log]
    for e1, e2 in zip(one.log, two.log):
        for key in e1:
            assert e2[key] == pytest.approx(e1[key], rel=1e-5, abs=1e-7), key
