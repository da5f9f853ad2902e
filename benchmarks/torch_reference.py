"""A straightforward PyTorch eager implementation of the contraction training step and of the batched
closed-loop rollout, with the same sizes and float32 networks as contractlearn's, for side-by-side
timing. The weights are copied from the JAX modules, so that both sides compute the same numbers
(checked by the ratio benchmark before it times anything).
"""

from __future__ import annotations

import numpy as np
import torch

ACT = {"silu": torch.nn.functional.silu, "tanh": torch.tanh}


def _mlp_from(eqx_mlp):
    layers = [(torch.tensor(np.asarray(l.weight), requires_grad=True), torch.tensor(np.asarray(l.bias), requires_grad=True))
              for l in eqx_mlp.layers]
    return layers


def _mlp(layers, z, act):
    for i, (w, b) in enumerate(layers):
        z = z @ w.T + b
        if i < len(layers) - 1:
            z = act(z)
    return z


def _t(a, dtype=torch.float32):
    return torch.tensor(np.asarray(a), dtype=dtype)


class Reference:
    """The policy u(x), the metric Theta(x) and the frozen learned model f'(x, u)."""

    def __init__(self, policy, metric, dynamics):
        self.p_layers = _mlp_from(policy.mlp)
        self.m_layers = _mlp_from(metric.mlp) if metric is not None else []
        self.d_layers = [(w.detach(), b.detach()) for w, b in _mlp_from(dynamics.mlp)]
        self.d_act = ACT[dynamics.activation]
        self.x_c, self.x_h = _t(policy.scaling.center), _t(policy.scaling.half_width)
        self.u_c, self.u_h, self.v_ref, self.x_ref = _t(policy.u_center), _t(policy.u_half), _t(policy.v_ref), _t(policy.x_ref)
        self.f_mean, self.f_std = _t(dynamics.feature_mean), _t(dynamics.feature_std)
        self.d_mean, self.d_std = _t(dynamics.delta_mean), _t(dynamics.delta_std)
        self.angles = list(dynamics.angle_indices)
        self.keep = [i for i in range(dynamics.n) if i not in self.angles]
        self.n = dynamics.n
        self.gamma, self.w_lb = (metric.gamma, metric.w_lb) if metric is not None else (1.0, 0.1)

    def params(self):
        return [t for layer in self.p_layers + self.m_layers for t in layer]

    def policy(self, x):
        z = (x - self.x_c) / self.x_h
        v = _mlp(self.p_layers, z, torch.tanh) - _mlp(self.p_layers, (self.x_ref - self.x_c) / self.x_h, torch.tanh)
        return self.u_c + self.u_h * torch.tanh(v + self.v_ref)

    def dynamics(self, x, u):
        if self.angles:
            a = x[..., self.angles]
            feats = torch.cat([x[..., self.keep], torch.sin(a), torch.cos(a), u], -1)
        else:
            feats = torch.cat([x, u], -1)
        z = (feats - self.f_mean) / self.f_std
        return x + _mlp(self.d_layers, z, self.d_act) * self.d_std + self.d_mean

    def metric(self, x):
        a = _mlp(self.m_layers, (x - self.x_c) / self.x_h, torch.tanh).reshape(*x.shape[:-1], self.n, self.n)
        eye = self.w_lb * torch.eye(self.n).expand(*x.shape[:-1], self.n, self.n)
        return torch.cat([self.gamma * torch.tanh(a), eye], -2)

    def g(self, x):
        return self.dynamics(x, self.policy(x))

    def loss(self, x_data, dz, x0s, k, z_ref, alpha=1.0):
        """The paper loss L_u + alpha L_tr, as contractlearn.contraction.policy_losses computes it."""
        x_next = self.g(x_data)
        dz_next = (self.g(x_data + dz * self.x_h) - x_next) / self.x_h
        norm = lambda v: torch.sqrt((v * v).sum(-1) + 1e-20)  # noqa: E731
        after = norm((self.metric(x_next) @ dz_next[..., None])[..., 0])
        before = norm((self.metric(x_data) @ dz[..., None])[..., 0])
        x = x0s
        for _ in range(k):
            x = self.g(x)
        l_tr = norm((x - self.x_c) / self.x_h - z_ref).mean()
        return (after - before).mean() + alpha * l_tr


def make_train_step(ref: Reference, lr=1e-3):
    opt = torch.optim.Adam(ref.params(), lr=lr)

    def step(x_data, dz, x0s, k, z_ref):
        opt.zero_grad(set_to_none=True)
        loss = ref.loss(x_data, dz, x0s, k, z_ref)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(ref.params(), 1.0)
        opt.step()
        return loss

    return step


def drone_step(x, u, dt=0.1, gravity=9.81):
    """The drone's RK4 step in float64 (contractlearn.systems.Drone)."""
    def f(x, u):
        v, force, phi, theta = x[..., 3:6], x[..., 6], x[..., 7], x[..., 8]
        acc = torch.stack([-force * torch.sin(theta), force * torch.cos(theta) * torch.sin(phi),
                           gravity - force * torch.cos(theta) * torch.cos(phi)], -1)
        return torch.cat([v, acc, u], -1)
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


@torch.no_grad()
def rollout(ref: Reference, x0s, horizon):
    x = x0s
    xs = [x]
    for _ in range(horizon):
        u = ref.policy(x.float()).double()
        x = drone_step(x, u)
        xs.append(x)
    return torch.stack(xs, 1)
