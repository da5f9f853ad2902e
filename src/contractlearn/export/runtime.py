"""Pure-NumPy inference of an exported contractlearn policy (and metric). Needs only numpy.

This file is copied verbatim beside ``policy.npz`` by ``contractlearn export --format numpy``:

    from policy_numpy import load
    policy = load("policy.npz")
    u = policy(x)             # x: [n] or [B, n] in the system's units; u in the control box U
    theta = policy.metric(x)  # Theta(x), [2n, n] (or [B, 2n, n]), if a metric was exported

A policy trained on (cos, sin) observations in angle coordinates (docs/byo.md) is exported to read
the observations: ``policy(o)`` takes the robot's observation vector, and ``policy.state(o)`` is the
state it turns it into (each (cos, sin) pair an angle atan2(sin, cos)).

The forward pass runs in float64 by default (``load(path, dtype=np.float32)`` for float32). The
trained networks run in float32 inside contractlearn, whose rounding (about 1e-5 on u for widths of
128) is larger than the difference between this file and the same network evaluated in float64.
"""

from __future__ import annotations

import json

import numpy as np

FORMAT = "contractlearn-numpy-policy"
VERSION = 1


def _mlp(layers, z):
    for i, (w, b) in enumerate(layers):
        z = z @ w.T + b
        if i < len(layers) - 1:
            z = np.tanh(z)
    return z


class NumpyPolicy:
    """u(x) = c_U + h_U tanh(v(x)), with v an MLP of the box-scaled state z = (x - c_X) / h_X."""

    def __init__(self, arrays, header, dtype=np.float64):
        self.header, self.dtype = header, dtype
        get = lambda k: np.asarray(arrays[k], dtype=dtype)  # noqa: E731
        self.x_center, self.x_half = get("x_center"), get("x_half")
        self.u_center, self.u_half = get("u_center"), get("u_half")
        self.x_ref, self.v_ref = get("x_ref"), get("v_ref")
        self.layers = [(get(f"policy_w{i}"), get(f"policy_b{i}")) for i in range(header["policy_layers"])]
        self.metric_layers = [(get(f"metric_w{i}"), get(f"metric_b{i}")) for i in range(header.get("metric_layers", 0))]
        self.exact_equilibrium = bool(header["exact_equilibrium"])
        self.observation = header.get("observation")  # {"n_obs", "pairs"}: the input is an observation

    def state(self, o):
        """The state of an observation: each (cos, sin) pair becomes atan2(sin, cos); the identity
        for a policy exported on states."""
        o = np.asarray(o, dtype=self.dtype)
        if not self.observation:
            return o
        sin_of = {int(c): int(s) for c, s in self.observation["pairs"]}
        dropped = set(sin_of.values())
        cols = [np.arctan2(o[..., sin_of[i]], o[..., i]) if i in sin_of else o[..., i]
                for i in range(int(self.observation["n_obs"])) if i not in dropped]
        return np.stack(cols, axis=-1)

    def _scaled(self, x):
        return (self.state(x) - self.x_center) / self.x_half

    def raw(self, x):
        v = _mlp(self.layers, self._scaled(x))
        if self.exact_equilibrium:
            v = v - _mlp(self.layers, (self.x_ref - self.x_center) / self.x_half)
        return v + self.v_ref

    def __call__(self, x):
        return self.u_center + self.u_half * np.tanh(self.raw(x))

    def metric(self, x):
        if not self.metric_layers:
            raise ValueError("no contraction metric was exported with this policy")
        n = self.x_center.shape[0]
        z = self._scaled(x)
        a = _mlp(self.metric_layers, z).reshape(np.shape(z)[:-1] + (n, n))
        low = self.header["metric_w_lb"] * np.broadcast_to(np.eye(n, dtype=self.dtype), a.shape)
        return np.concatenate([self.header["metric_gamma"] * np.tanh(a), low], axis=-2)


def load(path, dtype=np.float64) -> NumpyPolicy:
    """Load ``policy.npz`` (plain arrays plus a JSON header; no pickles)."""
    with np.load(path, allow_pickle=False) as f:
        header = json.loads(str(f["header"]))
        if header.get("format") != FORMAT or header.get("version") != VERSION:
            raise ValueError(f"{path}: not a {FORMAT} file of version {VERSION}")
        return NumpyPolicy({k: f[k] for k in f.files if k != "header"}, header, dtype)
