"""What the learned methods see of a system: its data view, with u_r estimated from the learned model.

The true system generates the data and evaluates the controllers; nothing else of it may reach
training or MPC. Its vector field and its equilibrium input u_r are exactly what a user with only
trajectories does not have. So the policies and MPC get a :class:`~contractlearn.systems.DataSystem`
built from the system's card (the boxes X, U, X0, the reference x_r, dt, the horizon and the names),
with u_r replaced by the input in U that makes x_r a fixed point of the *learned* model:

    u_r' = argmin_{u in U} ||f'(x_r, u) - x_r||,

found by L-BFGS-B from the centre of U and a few seeded starts in U.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from .angles import angles_of, difference

#: The card fields a data view keeps: what a user who has only trajectories and a card knows.
VIEW_FIELDS = ("name", "n", "m", "dt", "horizon", "state_names", "control_names", "state_box", "control_box",
               "initial_box", "x_ref", "angle_indices", "position_indices")


@dataclasses.dataclass(frozen=True)
class EquilibriumEstimate:
    """u_r estimated from the learned model, and how well it holds x_r there (SI units)."""

    u_ref: tuple[float, ...]
    #: ||f'(x_r, u_r') - x_r||, the learned model's drift at x_r under the estimate.
    residual: float
    #: The true u_r and its distance from the estimate, where a true system is known (for the report
    #: only: neither reaches training or MPC).
    u_ref_true: tuple[float, ...] | None = None
    distance_to_true: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> "EquilibriumEstimate":
        def floats(v):
            return None if v is None else tuple(float(x) for x in v)

        return cls(floats(doc["u_ref"]), float(doc["residual"]), floats(doc.get("u_ref_true")),
                   None if doc.get("distance_to_true") is None else float(doc["distance_to_true"]))

    def compared_with(self, u_true) -> "EquilibriumEstimate":
        u_true = np.asarray(u_true, np.float64)
        if not np.all(np.isfinite(u_true)):
            return self
        return dataclasses.replace(self, u_ref_true=tuple(float(v) for v in u_true),
                                   distance_to_true=float(np.linalg.norm(np.asarray(self.u_ref) - u_true)))


def estimate_u_ref(model, x_ref, control_box, *, starts: int = 8, seed: int = 0) -> EquilibriumEstimate:
    """The input in U that best holds ``x_ref`` still under ``model(x, u) -> x_next`` (module docstring)."""
    x_ref = jnp.asarray(x_ref, jnp.float64)
    low, high = np.asarray(control_box.low, np.float64), np.asarray(control_box.high, np.float64)

    @jax.jit
    def drift2(u):
        d = difference(model(x_ref, u).astype(jnp.float64), x_ref, angles_of(model))
        return jnp.sum(d * d)

    value_and_grad = jax.jit(jax.value_and_grad(drift2))

    def fun(u):
        v, g = value_and_grad(jnp.asarray(u, jnp.float64))
        return float(v), np.asarray(g, np.float64)

    rng = np.random.default_rng(seed)
    candidates = [0.5 * (low + high)] + [rng.uniform(low, high) for _ in range(max(starts - 1, 0))]
    best = None
    for u0 in candidates:
        res = scipy.optimize.minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=list(zip(low, high)),
                                      options={"maxiter": 200, "ftol": 1e-15, "gtol": 1e-12})
        if best is None or res.fun < best.fun:
            best = res
    u = np.clip(best.x, low, high)
    return EquilibriumEstimate(tuple(float(v) for v in u), float(np.sqrt(max(float(drift2(jnp.asarray(u))), 0.0))))


def data_view(system, model, *, seed: int = 0, estimate: EquilibriumEstimate | None = None):
    """``(view, estimate)``: the :class:`DataSystem` the learned methods get (module docstring) and
    the estimate of u_r it carries, compared with the true u_r where the system has one. An ``estimate``
    made earlier for the same model and seed is used as it is."""
    from .systems import DataSystem

    card = system.describe()
    view_card = {k: card[k] for k in VIEW_FIELDS if k in card}
    view = DataSystem.from_card(view_card, "system card")  # u_r: the centre of U until estimated
    if estimate is None:
        estimate = estimate_u_ref(model, view.x_ref, view.control_box, seed=seed)
        if system.has_true_dynamics:
            estimate = estimate.compared_with(card["u_ref"])
    return dataclasses.replace(view, u_ref=jnp.asarray(estimate.u_ref, jnp.float64)), estimate
