"""The networks' initialisation: equinox's default distribution, drawn without compiling."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from contractlearn.networks import mlp


def test_mlp_has_equinox_layout_and_default_distribution():
    key = jax.random.PRNGKey(3)
    ours = mlp(6, 4, 256, 3, activation=jax.nn.silu, key=key, dtype=jnp.float32)
    theirs = eqx.nn.MLP(6, 4, 256, 3, activation=jax.nn.silu, key=key, dtype=jnp.float32)
    # the same structure and shapes: a checkpoint of one loads into the other
    assert jax.tree.structure(ours) == jax.tree.structure(theirs)
    arrays = lambda net: jax.tree.leaves(eqx.filter(net, eqx.is_array))  # noqa: E731
    assert [a.shape for a in arrays(ours)] == [a.shape for a in arrays(theirs)]
    assert all(a.dtype == jnp.float32 for a in arrays(ours))
    for layer in ours.layers:
        lim = 1.0 / np.sqrt(layer.in_features)
        for a in (np.asarray(layer.weight), np.asarray(layer.bias)):
            assert np.all(np.abs(a) <= lim)
        # uniform on +-lim: variance lim^2 / 3 (256 x 256 draws: within 2% at 5 sigma)
        if layer.weight.size > 10000:
            assert abs(np.var(np.asarray(layer.weight)) / (lim**2 / 3) - 1) < 0.02


def test_mlp_is_a_function_of_its_key():
    a, b = (mlp(3, 2, 16, 2, activation=jnp.tanh, key=jax.random.PRNGKey(s), dtype=jnp.float32) for s in (0, 0))
    c = mlp(3, 2, 16, 2, activation=jnp.tanh, key=jax.random.PRNGKey(1), dtype=jnp.float32)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert not np.array_equal(a.layers[0].weight, c.layers[0].weight)
    # a typed key gives the same network as its raw data
    typed = mlp(3, 2, 16, 2, activation=jnp.tanh, key=jax.random.wrap_key_data(jax.random.PRNGKey(0)), dtype=jnp.float32)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(typed)))
