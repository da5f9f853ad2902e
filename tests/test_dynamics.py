import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn.data import Dataset
from contractlearn.dynamics import DTYPE, DynamicsConfig, LearnedDynamics, fit_dynamics, multistep_loss
from contractlearn.errors import CheckpointError

A = np.array([[1.0, 0.1], [-0.05, 0.98]])
B = np.array([[0.0], [0.1]])


def _linear_data(episodes=40, t=30, seed=0):
    rng = np.random.default_rng(seed)
    xs, us = [], []
    for _ in range(episodes):
        x = rng.uniform(-1, 1, 2)
        u = rng.uniform(-1, 1, (t, 1))
        traj = [x]
        for k in range(t):
            x = A @ x + B @ u[k]
            traj.append(x)
        xs.append(np.array(traj))
        us.append(u)
    return Dataset.from_episodes(xs, us)


def test_recovers_linear_system():
    ds = _linear_data()
    model, report = fit_dynamics(ds, config=DynamicsConfig(width=32, depth=2, steps=1500, eval_every=250, batch_size=256, learning_rate=3e-3))
    assert report.test_mse < 1e-5
    jac = jax.jacfwd(lambda x: model(x, jnp.zeros(1, DTYPE)))(jnp.zeros(2, DTYPE))
    np.testing.assert_allclose(np.asarray(jac), A, atol=0.02)


def test_multistep_loss_matches_hand_computation():
    import equinox as eqx
    model = LearnedDynamics(1, 1, width=2, depth=1, key=jax.random.PRNGKey(0))
    # zero network (and zero delta mean): f'(x, u) = x, so every h-step prediction is x_0
    arrays, static = eqx.partition(model.mlp, eqx.is_inexact_array)
    model = eqx.tree_at(lambda m: m.mlp, model, eqx.combine(jax.tree.map(jnp.zeros_like, arrays), static))
    xs = jnp.array([[[1.0], [2.0], [4.0]]], DTYPE)
    us = jnp.zeros((1, 2, 1), DTYPE)
    # errors (1 - 2)^2 = 1 and (1 - 4)^2 = 9, discount 0.5: (1 + 0.5 * 9) / 1.5
    assert float(multistep_loss(model, xs, us, 0.5)) == pytest.approx((1 + 0.5 * 9) / 1.5, rel=1e-6)


def test_save_load_bit_identical_and_errors(tmp_path):
    model = LearnedDynamics(4, 2, width=16, depth=2, angle_indices=(2,), key=jax.random.PRNGKey(1))
    model.save(tmp_path / "m")
    back = LearnedDynamics.load(tmp_path / "m", n=4, m=2)
    x, u = jnp.ones(4), jnp.ones(2)
    assert np.array_equal(np.asarray(model(x, u)), np.asarray(back(x, u)))
    with pytest.raises(CheckpointError, match="n"):
        LearnedDynamics.load(tmp_path / "m", n=10, m=2)
    raw = (tmp_path / "m.eqx").read_bytes()
    (tmp_path / "m.eqx").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        LearnedDynamics.load(tmp_path / "m")
    (tmp_path / "m.json").write_text('{"format_version": 99}')
    with pytest.raises(CheckpointError, match="format_version"):
        LearnedDynamics.load(tmp_path / "m")


def test_resume_continues_from_checkpoint(tmp_path):
    ds = _linear_data(episodes=12, t=20)
    cfg = DynamicsConfig(width=16, depth=1, steps=400, eval_every=100, checkpoint_every=100, batch_size=64, patience=100)
    full, _ = fit_dynamics(ds, config=cfg)
    # a run stopped after 200 steps leaves its checkpoint; the rerun resumes and ends identical
    calls = []

    class Stop(Exception):
        pass

    def stop_at_200(step, total, losses):
        calls.append(step)
        if step >= 200:
            raise Stop

    with pytest.raises(Stop):
        fit_dynamics(ds, config=cfg, checkpoint_dir=tmp_path, progress=stop_at_200)
    resumed_steps = []
    resumed, rep = fit_dynamics(ds, config=cfg, checkpoint_dir=tmp_path, progress=lambda s, t, l: resumed_steps.append(s))
    assert resumed_steps[0] == 300 and rep.steps_run == 400
    x, u = jnp.ones(2), jnp.ones(1)
    np.testing.assert_allclose(np.asarray(full(x, u)), np.asarray(resumed(x, u)), rtol=1e-6)


def test_training_runs_in_chunks_of_one_length():
    """400 steps with chunks of at most 250 run as 2 x 200 (one compilation), not 250 + 150."""
    import dataclasses

    from contractlearn.training import run_training

    @dataclasses.dataclass
    class State:
        step: int

    calls = []

    def run_chunk(state, n):
        calls.append(n)
        return State(state.step + n), {"loss": 1.0}

    run = run_training(State(0), run_chunk, name="t", config_json={}, total=400, chunk=250, checkpoint_every=500)
    assert calls == [200, 200] and run.state.step == 400
    calls.clear()
    run_training(State(0), run_chunk, name="t", config_json={}, total=3000, chunk=250, checkpoint_every=500)
    assert calls == [250] * 12
