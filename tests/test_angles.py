"""Angles the short way round: known answers across +-pi."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contractlearn.angles import difference, wrap, wrap_angles
from contractlearn.contraction import sample_ball
from contractlearn.data import Dataset
from contractlearn.dynamics import LearnedDynamics, compute_stats
from contractlearn.evaluation import Trajectories, evaluate_trajectories
from contractlearn.scaling import StateScaling, ball_point, scaled_error
from contractlearn.systems import Box

PI = math.pi


def test_wrap_known_values_and_identity_inside():
    np.testing.assert_allclose(wrap(np.array([PI + 0.1, -PI - 0.1, 3 * PI, 0.5])), [-PI + 0.1, PI - 0.1, -PI, 0.5],
                               atol=1e-12)
    inside = np.linspace(-PI, PI, 1001)[:-1]
    assert np.array_equal(wrap(inside), inside)  # bit for bit: data that never cross +-pi are unchanged
    assert np.array_equal(np.asarray(wrap(jnp.asarray(inside))), inside)
    x = np.array([[PI + 0.2, 7.0]])
    np.testing.assert_allclose(wrap_angles(x, (0,)), [[-PI + 0.2, 7.0]], atol=1e-12)  # only the angle wraps


def test_tracking_error_of_pi_minus_against_minus_pi_plus_is_two_hundredths():
    x, x_ref = np.array([PI - 0.01, 1.0]), np.array([-PI + 0.01, 1.0])
    np.testing.assert_allclose(difference(x, x_ref, (0,)), [-0.02, 0.0], atol=1e-12)
    # the evaluation's error norm, and the policy's scaled tracking error
    traj = Trajectories(states=np.tile(x, (1, 3, 1)), controls=np.zeros((1, 2, 1)))
    ev = evaluate_trajectories(traj, x_ref, angle_indices=(0,))
    np.testing.assert_allclose(ev.error, 0.02, atol=1e-12)
    assert evaluate_trajectories(traj, x_ref).error[0, 0] == pytest.approx(2 * PI - 0.02)  # unwrapped: the far way
    scaling = StateScaling.from_box(Box([-PI, -2.0], [PI, 2.0]))
    z_ref = scaling.to_scaled(jnp.asarray(x_ref, jnp.float32))
    assert float(scaled_error(scaling, jnp.asarray(x, jnp.float32), z_ref, (0,))) == pytest.approx(0.02 / PI, rel=1e-4)
    # divergence is judged on the wrapped angle: spinning round (here to 3.5 pi, past the divergence box of
    # twice X) leaves no box
    box = Box([-PI, -2.0], [PI, 2.0])
    swung = Trajectories(states=np.array([[[PI - 0.1, 1.0], [2 * PI, 1.0], [3.5 * PI, 1.0]]]), controls=np.zeros((1, 2, 1)))
    assert not evaluate_trajectories(swung, x_ref, state_box=box, angle_indices=(0,)).diverged[0]
    assert evaluate_trajectories(swung, x_ref, state_box=box).diverged[0]


def test_increment_across_pi_is_small_and_the_model_wraps_its_next_state(tmp_path):
    """theta goes pi - 0.05 -> -pi + 0.05: an increment of +0.1, not -2 pi + 0.1."""
    rows = ["episode,t,x_theta,x_omega,u_tau", f"0,0.0,{PI - 0.05},1.0,0.0", f"0,0.1,{-PI + 0.05},1.0,0.0",
            f"0,0.2,{-PI + 0.15},1.0,"]
    (tmp_path / "swing.csv").write_text("\n".join(rows) + "\n")
    ds = Dataset.load(tmp_path / "swing.csv")
    stats = compute_stats(ds, (0,))
    np.testing.assert_allclose(stats["delta_mean"], [0.1, 0.0], atol=1e-9)
    # a model whose increment is exactly the data's mean (zero network output) steps across +-pi
    model = LearnedDynamics(2, 1, width=4, depth=1, angle_indices=(0,), key=jax.random.PRNGKey(0), stats=stats)
    model = eqx.tree_at(lambda m: m.mlp, model, jax.tree_util.tree_map(lambda a: jnp.zeros_like(a) if eqx.is_array(a) else a, model.mlp))
    nxt = np.asarray(model(jnp.asarray([PI - 0.05, 1.0], jnp.float32), jnp.zeros(1, jnp.float32)))
    np.testing.assert_allclose(nxt, [-PI + 0.05, 1.0], atol=1e-5)
    assert -PI <= nxt[0] < PI


def test_ball_sample_around_an_angle_near_pi_wraps_and_keeps_its_displacement():
    scaling = StateScaling.from_box(Box([-PI, -2.0], [PI, 2.0]))
    x = jnp.asarray([PI - 0.01, 0.0], jnp.float32)
    dz = sample_ball(jax.random.PRNGKey(0), (512,), 2, 0.05)
    pts = np.asarray(jax.vmap(lambda d: ball_point(scaling, x, d, (0,)))(dz))
    assert np.all(pts[:, 0] >= -PI) and np.all(pts[:, 0] < PI)
    crossed = pts[:, 0] < 0  # the samples past pi, now near -pi
    assert 0.2 < crossed.mean() < 0.8
    # each sample is still x plus its displacement, the short way round
    disp = difference(pts.astype(np.float64), np.asarray(x, np.float64), (0,)) / np.asarray(scaling.half_width)
    np.testing.assert_allclose(disp, np.asarray(dz), atol=1e-5)
    assert np.all(np.linalg.norm(disp, axis=1) < 0.05 + 1e-6)
