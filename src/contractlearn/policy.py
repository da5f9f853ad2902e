"""The policy u(x) and the contraction metric Theta(x) (paper Section 4)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from .checkpoint import rebuild, save_checkpoint
from .dynamics import DTYPE
from .networks import mlp, tanh
from .scaling import StateScaling


class Policy(eqx.Module):
    """u(x) = c_U + h_U tanh(v(x)), so u lies in the open box U by construction.

    ``v`` is an MLP of the box-scaled state. With ``exact_equilibrium`` the network output is shifted so
    that ``v(x_r) = atanh((u_r - c_U) / h_U)``, i.e. ``u(x_r) = u_r`` exactly.
    """

    mlp: eqx.nn.MLP
    scaling: StateScaling
    u_center: Float[Array, " m"]
    u_half: Float[Array, " m"]
    x_ref: Float[Array, " n"]
    v_ref: Float[Array, " m"]
    exact_equilibrium: bool = eqx.field(static=True)
    width: int = eqx.field(static=True)
    depth: int = eqx.field(static=True)

    def __init__(self, system, *, width=128, depth=2, exact_equilibrium=True, key: PRNGKeyArray):
        self.scaling = StateScaling.from_box(system.state_box)
        self.u_center = jnp.asarray(system.control_box.center, DTYPE)
        self.u_half = jnp.asarray(system.control_box.half_width, DTYPE)
        self.x_ref = jnp.asarray(system.x_ref, DTYPE)
        self.v_ref = jnp.arctanh(jnp.clip((jnp.asarray(system.u_ref, DTYPE) - self.u_center) / self.u_half, -0.999, 0.999))
        self.exact_equilibrium = bool(exact_equilibrium)
        self.width, self.depth = int(width), int(depth)
        self.mlp = mlp(system.n, system.m, width, depth, activation=tanh, key=key, dtype=DTYPE)
        # start near u_ref: a zero last layer makes the initial policy the equilibrium input
        self.mlp = eqx.tree_at(lambda p: (p.layers[-1].weight, p.layers[-1].bias), self.mlp,
                               (self.mlp.layers[-1].weight * 0.01, jnp.zeros(system.m, DTYPE)))

    def raw(self, x):
        v = self.mlp(self.scaling.to_scaled(x.astype(self.u_center.dtype)))  # the networks' dtype (DTYPE)
        if self.exact_equilibrium:
            v = v - self.mlp(self.scaling.to_scaled(self.x_ref))
        return v + self.v_ref

    def __call__(self, x: Float[Array, " n"]) -> Float[Array, " m"]:
        return self.u_center + self.u_half * jnp.tanh(self.raw(x))


class ContractionMetric(eqx.Module):
    """Theta(x) = [gamma tanh(A(z)); w_lb I] in R^{2n x n}, z the box-scaled state.

    Bounded: every entry has |Theta_ij| <= max(gamma, w_lb) = gamma. Uniformly full rank:
    Theta^T Theta = gamma^2 tanh(A)^T tanh(A) + w_lb^2 I >= w_lb^2 I, so sigma_min(Theta) >= w_lb for
    every x. Both hold by construction, whatever the weights, so the difference-of-norms loss cannot be
    driven to minus infinity by inflating Theta. Theta acts on box-scaled displacements.
    """

    mlp: eqx.nn.MLP
    scaling: StateScaling
    n: int = eqx.field(static=True)
    gamma: float = eqx.field(static=True)
    w_lb: float = eqx.field(static=True)
    width: int = eqx.field(static=True)
    depth: int = eqx.field(static=True)
    constant: bool = eqx.field(static=True)

    def __init__(self, system, *, width=128, depth=2, gamma=1.0, w_lb=0.1, constant=False, key: PRNGKeyArray):
        if not 0 < w_lb <= gamma:
            raise ValueError(f"need 0 < w_lb <= gamma, got w_lb={w_lb}, gamma={gamma}")
        self.n = system.n
        self.gamma, self.w_lb = float(gamma), float(w_lb)
        self.constant = bool(constant)
        # a constant metric is the bias of one linear layer (its input is held at zero)
        self.width, self.depth = (0, 0) if self.constant else (int(width), int(depth))
        self.scaling = StateScaling.from_box(system.state_box)
        self.mlp = mlp(system.n, system.n * system.n, max(self.width, 1), self.depth, activation=tanh,
                       key=key, dtype=DTYPE)

    def state_mlp(self) -> eqx.nn.MLP:
        """The network as a function of the scaled state, for exporters: for a constant metric, its one
        layer with the input weights zeroed (the same function as feeding it zeros)."""
        if not self.constant:
            return self.mlp
        return eqx.tree_at(lambda net: net.layers[0].weight, self.mlp, jnp.zeros_like(self.mlp.layers[0].weight))

    def __call__(self, x: Float[Array, " n"]) -> Float[Array, "2n n"]:
        dtype = self.scaling.center.dtype  # the networks' dtype (DTYPE)
        z = self.scaling.to_scaled(x.astype(dtype))
        a = self.mlp(jnp.zeros_like(z) if self.constant else z).reshape(self.n, self.n)
        return jnp.concatenate([self.gamma * jnp.tanh(a), self.w_lb * jnp.eye(self.n, dtype=dtype)], axis=0)


def cast_floats(module, dtype):
    """``module`` with every floating-point array leaf in ``dtype`` (the same function, another precision)."""
    return jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if eqx.is_array(a) and jnp.issubdtype(a.dtype, jnp.floating) else a, module)


def save_policy(path, policy: Policy, metric: ContractionMetric | None, system, extra=None) -> None:
    header = {"kind": "policy", "n": system.n, "m": system.m, "system": system.name,
              "policy": {"width": policy.width, "depth": policy.depth, "exact_equilibrium": policy.exact_equilibrium},
              "metric": None if metric is None else {"width": metric.width, "depth": metric.depth,
                                                     "gamma": metric.gamma, "w_lb": metric.w_lb,
                                                     "constant": metric.constant},
              **(extra or {})}
    save_checkpoint(path, (policy, metric), header)


def load_policy(path, system) -> tuple[Policy, ContractionMetric | None, dict]:
    def build(h):
        key = jax.random.PRNGKey(0)
        pol = Policy(system, key=key, **h["policy"])
        met = None if h["metric"] is None else ContractionMetric(system, key=key, **h["metric"])
        return (pol, met)

    (pol, met), header = rebuild(path, "policy", build, n=system.n, m=system.m)
    return pol, met, header
