"""A teacher for policy training: MPC's closed loops on the learned model, as in guided policy search.

Where the input saturates, a policy must sometimes swing away from x_r and come back. Gradient descent
on L_tr through a k-step rollout rarely finds that, while receding-horizon iLQR on the same learned
model often does (docs/results.md, the swing-up pendulum). :func:`mpc_teacher` runs MPC on the learned
model from starts in X0 and keeps the states it visits with its inputs there;
``PolicyConfig.teacher_weight`` then adds their mean squared difference from u(x) to every objective
alike. Everything here is the learned model's: no true system reaches it.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .angles import angles_of, difference
from .evaluation import rollout
from .mpc import MPCConfig, MPCController


@dataclasses.dataclass(frozen=True)
class Teacher:
    """States (``[N, n]``) and the teacher's inputs there (``[N, m]``), and the fraction of its
    closed loops that ended near x_r (``converged``)."""

    states: np.ndarray
    controls: np.ndarray
    converged: float


def mpc_teacher(system, model, *, starts: int = 256, horizon: int | None = None, seed: int = 0,
                config: MPCConfig = MPCConfig(), keep: float | None = 0.05) -> Teacher:
    """MPC (``config``) on ``model`` from ``starts`` states drawn uniformly in ``system``'s X0, for
    ``horizon`` steps (default the system's). ``system`` gives the boxes, x_r and u_r: pass the data
    view (:func:`contractlearn.data_view`). With ``keep``, only closed loops whose last state is within
    ``keep`` of x_r (box-scaled norm) teach: a loop that fails would teach its failure."""
    horizon = int(horizon if horizon is not None else system.horizon)
    x0s = np.asarray(system.initial_box.sample(jax.random.PRNGKey(seed), starts), np.float64)
    traj = rollout(model, MPCController.for_system(system, model, config), x0s, horizon)
    half = np.asarray(system.state_box.half_width, np.float64)
    last = np.asarray(difference(traj.states[:, -1], np.asarray(system.x_ref, np.float64), angles_of(model)))
    ok = np.linalg.norm(last / half, axis=-1) < (np.inf if keep is None else keep)
    xs, us = traj.states[ok, :-1], traj.controls[ok]
    return Teacher(xs.reshape(-1, xs.shape[-1]), us.reshape(-1, us.shape[-1]), float(ok.mean()))
