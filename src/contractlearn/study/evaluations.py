"""Where and how every method of one system is evaluated: the starts (the true dynamics from X0, or the
learned model from held-out episodes), the id that keys every evaluation on them, and the perturbation
scenarios. Each job that evaluates a method (the policy jobs, MPC, the d3rlpy baselines) uses these, so
that an evaluation has the same key whichever job runs it."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..data import Dataset
from ..dynamics import DTYPE, DynamicsConfig
from ..evaluation import Criterion
from ..scenarios import ProcessNoise, Scenario, disturbance_of, evaluate_scenario, scenarios_for
from .config import StudyConfig
from .folder import RunFolder
from .stages import EvaluationStage, key_of


def scenarios_of(system, config: StudyConfig) -> list[Scenario]:
    """The perturbation scenarios of the study: none where there are no true dynamics to perturb."""
    return scenarios_for(system, config.scenarios) if system.has_true_dynamics else []


@dataclasses.dataclass(frozen=True)
class EvaluationSetup:
    """Where one system's methods are evaluated, and the id that keys every evaluation there."""

    criterion: Criterion
    #: the keyword arguments of :func:`~contractlearn.evaluation.evaluate` (the starts, and the learned model
    #: where evaluation runs on it)
    kwargs: dict[str, Any]
    evaluated_on: str
    id: str


def evaluation_setup(system, config: StudyConfig, ds: Dataset, data_key: str, model0) -> EvaluationSetup:
    """The true dynamics from X0, or (dataset-only) learned model 0 from the first states of the held-out
    episodes; the id covers the starts, the criterion and the data."""
    criterion = Criterion()
    if system.has_true_dynamics:
        kwargs, evaluated_on = {"n_starts": config.n_starts, "seed": config.seed + 1000}, "true dynamics, starts drawn from X0"
    else:
        _, val, test = ds.split(seed=DynamicsConfig().split_seed)
        firsts = np.stack([x[0] for d in (val, test) for x, _ in d.episodes()])
        kwargs = {"x0s": jax.numpy.asarray(firsts, DTYPE), "step": model0}
        evaluated_on = f"learned model 0, from the first states of the {len(firsts)} held-out episodes"
    return EvaluationSetup(criterion, kwargs, evaluated_on,
                           key_of(config.n_starts, config.seed, criterion.to_json(), evaluated_on, data_key))


def scenario_stage(system, config: StudyConfig, criterion: Criterion, folder: Path, key: str, label: str,
                   scenario: Scenario, make_controller, metric_of=None) -> EvaluationStage:
    """One method under one scenario, from the nominal evaluation's starts. With ``metric_of``, a
    function returning ``(policy, metric)``, the summary carries the contraction tube under noise."""

    def go():
        ev, traj = evaluate_scenario(system, make_controller(), scenario, n_starts=config.n_starts,
                                     seed=config.seed + 1000, criterion=criterion)
        summary = ev.summary()
        if metric_of is not None and isinstance(scenario, ProcessNoise):
            from ..tube import predict_tube

            w = disturbance_of(system, scenario, n_starts=config.n_starts, seed=config.seed + 1000)
            summary["tube"] = predict_tube(system, *metric_of(), traj.states, w, seed=config.seed).to_json()
        return summary, {"error": np.asarray(ev.error, np.float32)}

    return EvaluationStage(RunFolder.scenario(folder, scenario.name), key_of(key, scenario.to_json()),
                           f"{label} under {scenario.name}", go)
