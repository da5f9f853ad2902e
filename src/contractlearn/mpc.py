"""Receding-horizon iLQR MPC on a learned (or any) model: the paper's MPC baseline.

At every step, for every state in the batch, diffilqrax solves

    min_v  sum_{t<H} q ||z_t||^2 + r ||w_t||^2  +  q_H ||z_H||^2,
    z = (x - x_r) / h_x,   w = (v - v_r) / h_u,   x_{t+1} = f'(x_t, squash(v_t)),

with ``h_x`` and ``h_u`` the half-widths of X and U (the box scaling of :mod:`contractlearn.scaling`),
``q = 100`` and ``r = 1000`` as in the paper, and applies the first input. The input is kept in U by
the same tanh squash the data generator uses, so every applied input lies in U by construction; the
cost is on the unsquashed ``v`` because a cost on the squashed input is non-convex in saturation.
Near the reference ``squash(v) ~ v``, so ``w`` is the box-scaled input there.

The next solve is warm-started from the previous solution shifted by one step, with ``v_r`` appended.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, Callable, ClassVar, Literal

import diffilqrax  # noqa: F401  (switches on float64 for the solver)
import equinox as eqx
import jax
import jax.numpy as jnp
from diffilqrax.batch import batched_ilqr_solver
from diffilqrax.typs import iLQRParams, ModelDims, System

from .angles import angles_of, difference
from .config import FrozenConfig, Strategy
from .controllers import AbstractController
from .systems.base import Box


class TerminalCost(Strategy):
    """The cost on the final state of each plan, as a matrix P: (x - x_r)' P (x - x_r) in SI units."""

    @abc.abstractmethod
    def matrix(self, mpc: "MPCController") -> jax.Array:
        """P for the controller's model, weights and boxes."""


@dataclasses.dataclass(frozen=True)
class LQRTerminal(TerminalCost):
    """The LQR cost-to-go of ``steps`` more steps of the model linearised at (x_r, u_r): the Riccati
    recursion from Q. It tends to the infinite-horizon solution where one exists, and stays finite where
    the linearisation is not stabilisable, as for the car at rest. It lets a short plan act like a long
    one near x_r."""

    kind: ClassVar[str] = "lqr"
    steps: int = 100

    def matrix(self, mpc):
        import numpy as np

        q_diag, r_diag = mpc._weights()
        jacobians = _jacobians(mpc.model, mpc.control_box, mpc.config.constraint == "squash", mpc.x_ref, mpc.v_ref)
        a, b = (np.asarray(j, np.float64) for j in jacobians)
        q, r = np.diag(np.asarray(q_diag)), np.diag(np.asarray(r_diag))
        p = q
        for _ in range(self.steps):
            k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
            p = q + a.T @ p @ (a - b @ k)
            p = 0.5 * (p + p.T)
        if not np.isfinite(p).all():
            raise ValueError("MPC LQRTerminal: the Riccati recursion of the linearised model overflowed; "
                             "use WeightTerminal")
        return jnp.asarray(p)


@eqx.filter_jit
def _jacobians(model, control_box: Box, squash: bool, x, v):
    """(df/dx, df/dv) of the model at (x, v), v the unsquashed input. Jitted: run op by op, the
    Jacobian of an MLP compiled a program for each operation, about 2 s per controller."""

    def f(x, v):
        return model(x, control_box.squash(v) if squash else v).astype(jnp.float64)

    return jax.jacfwd(f, argnums=(0, 1))(x, v)


@dataclasses.dataclass(frozen=True)
class WeightTerminal(TerminalCost):
    """``weight`` ||z||^2 on the box-scaled final error; ``None`` means the state weight."""

    kind: ClassVar[str] = "weight"
    weight: float | None = None

    def matrix(self, mpc):
        scale = mpc.config.state_weight if self.weight is None else self.weight
        return jnp.diag(scale / mpc.state_box.half_width**2)


@dataclasses.dataclass(frozen=True)
class MPCConfig(FrozenConfig):
    """Settings of :class:`MPCController` (weights act on box-scaled errors, see the module docstring)."""

    horizon: int = 10
    state_weight: float = 100.0
    control_weight: float = 1000.0
    #: Cost on the final state of each plan (:class:`LQRTerminal` or :class:`WeightTerminal`).
    terminal: TerminalCost = LQRTerminal()
    #: iLQR iterations per MPC step. Warm-started from the shifted plan, few are needed; the choice is
    #: measured in docs/baselines.md.
    max_iter: int = 1
    #: KKT tolerance. A float32 learned model leaves gradient noise well above 1e-6, so on such a
    #: model the iterations usually run to ``max_iter``.
    kkt_tol: float = 1e-6
    #: Armijo line search in each iteration; without it a full step that raises the cost is
    #: rejected and the regularisation raised instead (several times cheaper per iteration).
    line_search: bool = False
    #: "squash" keeps inputs in U by construction; "none" optimises u directly (then clipped to U),
    #: which makes the problem exactly LQ on a linear model.
    constraint: Literal["squash", "none"] = "squash"
    strategy: Literal["vmap", "map"] = "vmap"
    chunk: int = 16


class MPCController(AbstractController):
    """Batched receding-horizon iLQR through ``model(x, u) -> x_next`` (one sample)."""

    model: Callable
    state_box: Box
    control_box: Box
    x_ref: jax.Array
    u_ref: jax.Array
    v_ref: jax.Array
    terminal_matrix: jax.Array
    config: MPCConfig = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def __init__(self, model, state_box, control_box, x_ref, u_ref, config: MPCConfig = MPCConfig(), dt: float = 0.1):
        self.model, self.state_box, self.control_box = model, state_box, control_box
        self.x_ref = jnp.asarray(x_ref, jnp.float64)
        self.u_ref = jnp.asarray(u_ref, jnp.float64)
        self.config, self.dt = config, float(dt)
        self.v_ref = self._from_input(self.u_ref)
        self.terminal_matrix = self._terminal_matrix()

    @classmethod
    def for_system(cls, system, model: Callable, config: MPCConfig = MPCConfig()) -> "MPCController":
        """MPC on ``model`` with the boxes, reference and time step of ``system``."""
        return cls(model, system.state_box, system.control_box, system.x_ref, system.u_ref, config, float(system.dt))

    def _weights(self):
        h_x, h_u = self.state_box.half_width, self.control_box.half_width
        return self.config.state_weight / h_x**2, self.config.control_weight / h_u**2

    def _terminal_matrix(self) -> jax.Array:
        """P with terminal cost (x - x_r)' P (x - x_r), in SI units."""
        return self.config.terminal.matrix(self)

    # --- the optimal-control problem ----------------------------------------------------------
    def _to_input(self, v):
        return self.control_box.squash(v) if self.config.constraint == "squash" else v

    def _from_input(self, u):
        # stay strictly inside U so that the inverse is finite
        return self.control_box.unsquash(u, limit=0.999) if self.config.constraint == "squash" else u

    def problem(self) -> System:
        cfg = self.config
        q_diag, r_diag = self._weights()
        v_ref = self.v_ref
        p_final = self.terminal_matrix

        angles = angles_of(self.model)

        def cost(t, x, v, theta):
            e, w = difference(x, self.x_ref, angles), v - v_ref
            return e @ (q_diag * e) + w @ (r_diag * w)

        def costf(x, theta):
            e = difference(x, self.x_ref, angles)
            return e @ p_final @ e

        def dynamics(t, x, v, theta):
            return self.model(x, self._to_input(v)).astype(x.dtype)

        return System(cost, costf, dynamics, ModelDims(n=self.x_ref.shape[0], m=self.u_ref.shape[0],
                                                       horizon=cfg.horizon, dt=self.dt))

    def plan(self, x0s, v_init) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Solve the batch of H-step problems: ``(xs [B,H+1,n], vs [B,H,m], converged [B], iters [B])``."""
        cfg = self.config
        b = x0s.shape[0]
        params = iLQRParams(x0=x0s, theta=jnp.zeros((b, 1), x0s.dtype))
        (xs, vs, _), _, _, converged, iters = batched_ilqr_solver(
            self.problem(), params, v_init, strategy=cfg.strategy, batch_size=cfg.chunk,
            max_iter=cfg.max_iter, kkt_tol=cfg.kkt_tol, use_linesearch=cfg.line_search,
            # with tau = 0.5, alpha_init = 2 tries the full Newton step first (exact on an LQ problem)
            alpha_init=2.0, return_info=True)
        return xs, vs, converged, iters

    # --- the controller interface ------------------------------------------------------------------
    def reset(self, x0s) -> dict[str, Any]:
        b = x0s.shape[0]
        return {"v": jnp.broadcast_to(self.v_ref, (b, self.config.horizon, self.v_ref.shape[0])).astype(jnp.float64),
                "iters": jnp.zeros((b,), jnp.int32)}

    def act(self, state, xs):
        x = xs.astype(jnp.float64)
        _, vs, _, iters = self.plan(x, state["v"])
        u = jnp.clip(self._to_input(vs[:, 0]), self.control_box.low, self.control_box.high)
        shifted = jnp.concatenate([vs[:, 1:], jnp.broadcast_to(self.v_ref, vs[:, :1].shape)], axis=1)
        return u.astype(xs.dtype), {"v": shifted, "iters": iters.astype(jnp.int32)}
