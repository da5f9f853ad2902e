"""The MLPs of the model, the policy and the metric, built without compiling anything.

``eqx.nn.MLP`` draws each layer with ``jax.random`` op by op, and on the CPU every new layer shape
compiles the threefry generator again: building the three built-in systems' policy, metric and model
took 8.8 s in a fresh process (BENCHMARKS.md), and every process and checkpoint load pays it. Here
the layout comes from ``eqx.filter_eval_shape`` (traced, never compiled) and the weights are drawn by
NumPy from equinox's default distribution: each Linear's weight and bias uniform in +-1/sqrt(fan_in).
The same nine networks take 2.6 s.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np



def silu_slope_body(x):
    """silu'(x) = s (1 + x (1 - s)), s = logistic(x)."""
    s = jax.nn.sigmoid(x)
    return s * (1.0 + x * (1.0 - s))


def tanh_slope_body(x):
    """tanh'(x) = 1 - tanh(x)^2."""
    return 1.0 - jnp.tanh(x) ** 2


#: the slopes as called functions: ``verify`` encloses each call as one elementwise function, once
#: ``verify.ranges.same_computation`` has found its body to be the one above
silu_slope = jax.jit(silu_slope_body)
tanh_slope = jax.jit(tanh_slope_body)


@jax.custom_jvp
def silu(x):
    """x logistic(x), as ``jax.nn.silu``, whose derivative is :func:`silu_slope` times the tangent: the
    Jacobian of a network with silu layers then holds one call of the slope a layer, which ``verify``
    encloses as one function (as the product of its parts, a third-order Taylor remainder grows through
    every multiplication)."""
    return jax.nn.silu(x)


@silu.defjvp
def _silu_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return silu(x), silu_slope(x) * t


def mlp(in_size: int, out_size: int, width: int, depth: int, *, activation: Callable, key, dtype) -> eqx.nn.MLP:
    """An ``eqx.nn.MLP`` with equinox's default initialisation, drawn from a NumPy generator seeded by
    ``key`` (a JAX PRNG key): the same key gives the same weights."""
    layout = eqx.filter_eval_shape(lambda: eqx.nn.MLP(in_size, out_size, width, depth, activation=activation,
                                                      key=jax.random.PRNGKey(0), dtype=dtype))
    seed = np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key)
    rng = np.random.default_rng(seed.astype(np.uint64).ravel())

    def draw(layer: eqx.nn.Linear) -> eqx.nn.Linear:
        lim = 1.0 / np.sqrt(layer.in_features)
        weight = jnp.asarray(rng.uniform(-lim, lim, layer.weight.shape), dtype)
        bias = jnp.asarray(rng.uniform(-lim, lim, layer.bias.shape), dtype)
        return eqx.tree_at(lambda lin: (lin.weight, lin.bias), layer, (weight, bias))

    return eqx.tree_at(lambda net: net.layers, layout, tuple(draw(layer) for layer in layout.layers))


@jax.custom_jvp
def tanh(x):
    """``jnp.tanh``, whose derivative is :data:`tanh_slope` times the tangent (see :func:`silu`)."""
    return jnp.tanh(x)


@tanh.defjvp
def _tanh_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return tanh(x), tanh_slope(x) * t
