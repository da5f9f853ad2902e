"""Deployment artifacts of a trained policy: dependency-free NumPy, and ONNX (:mod:`.onnx_graph`, the onnx extra).

``export_numpy`` writes a folder holding ``policy.npz`` (the weights, scalings and a JSON header:
plain arrays, no code) and ``policy_numpy.py`` (:mod:`contractlearn.export.runtime`, copied verbatim),
so that a robot computer with only NumPy evaluates u(x), and Theta(x), without JAX or contractlearn.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from .._io import atomic_path, write_npz
from . import runtime


def _layers(mlp, prefix: str) -> dict[str, np.ndarray]:
    out = {}
    for i, layer in enumerate(mlp.layers):
        out[f"{prefix}_w{i}"] = np.asarray(layer.weight)
        out[f"{prefix}_b{i}"] = np.asarray(layer.bias)
    return out


def export_numpy(policy, out: str | os.PathLike, metric=None, info: dict | None = None, observation=None) -> Path:
    """Write ``out/policy.npz`` and ``out/policy_numpy.py``; returns the folder. With ``observation``
    (a :class:`contractlearn.circles.CircleCoordinates`) the exported policy reads observations."""
    out = Path(out)
    header = {"format": runtime.FORMAT, "version": runtime.VERSION, "n": int(policy.x_ref.shape[0]),
              "m": int(policy.u_center.shape[0]), "policy_layers": len(policy.mlp.layers),
              "exact_equilibrium": bool(policy.exact_equilibrium), **(info or {})}
    if observation is not None:
        header["observation"] = observation.to_json()
    arrays = {"x_center": policy.scaling.center, "x_half": policy.scaling.half_width, "u_center": policy.u_center,
              "u_half": policy.u_half, "x_ref": policy.x_ref, "v_ref": policy.v_ref, **_layers(policy.mlp, "policy")}
    if metric is not None:
        header.update(metric_layers=len(metric.mlp.layers), metric_gamma=metric.gamma, metric_w_lb=metric.w_lb)
        arrays.update(_layers(metric.state_mlp(), "metric"))
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    write_npz(out / "policy.npz", header=np.asarray(json.dumps(header)), **arrays)
    with atomic_path(out / "policy_numpy.py") as tmp:
        shutil.copyfile(runtime.__file__, tmp)
    return out


def as_float64(module):
    """The same network with every float leaf in float64, as :class:`~contractlearn.PolicyController` runs it."""
    import jax.numpy as jnp

    from ..policy import cast_floats

    return cast_floats(module, jnp.float64)


def deployed(module, observation):
    """``module`` (a policy or a metric of states) reading observations, where there are any."""
    if observation is None:
        return module
    from ..circles import ObservationPolicy

    return ObservationPolicy(module, observation)


def verify_numpy(folder: str | os.PathLike, policy, metric, states: np.ndarray, observation=None) -> dict[str, float]:
    """Largest differences on ``states`` between the exported NumPy policy and the JAX policy: as
    contractlearn's controllers run it (float64), and as it trains (float32, about 1e-5 of rounding).
    With ``observation`` both are fed the observations of ``states``."""
    import jax

    exported = runtime.load(Path(folder) / "policy.npz")
    if observation is not None:
        states = np.asarray(observation.to_observation(np.asarray(states, np.float64)))
        policy, metric = deployed(policy, observation), None if metric is None else deployed(metric, observation)
    u_np = exported(states)
    out = {"u_vs_float64_jax": float(np.max(np.abs(u_np - np.asarray(jax.vmap(as_float64(policy))(states))))),
           "u_vs_float32_jax": float(np.max(np.abs(u_np - np.asarray(jax.vmap(policy)(states))))),
           "points": int(len(states))}
    if metric is not None:
        out["theta_vs_float64_jax"] = float(np.max(np.abs(exported.metric(states)
                                                          - np.asarray(jax.vmap(as_float64(metric))(states)))))
    return out
