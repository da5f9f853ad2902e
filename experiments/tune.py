"""Equal-budget tuning of every method of the study, on the learned model only.

Each method gets the same number of configurations, four, the same data and the same learned model:

* the paper loss, the rate variant and the paper's ablation: k in {40, 60} steps and the form of L_tr
  (final, mean), the settings the three share;
* the tracking-only policy: its horizon in {40, 60} and its discount in {0.95, 1.0};
* BC: steps in {2500, 5000} and the learning rate in {3e-4, 1e-3};
* MPC: (horizon, iterations, terminal cost) in {(10, 1, LQR), (20, 1, LQR), (10, 3, LQR), (10, 1, weight)};
* CQL: steps in {2500, 5000} and the conservative weight in {1, 5} (with ``--methods ...,cql``).

What a method sees of the system is its data view (``contractlearn.equilibrium.data_view``): the boxes,
and u_r estimated from the learned model; never the vector field or the true u_r. A configuration is
*selected on the learned model only*: the closed loop on f' from the first states of the training
episodes, ranked by stabilised fraction and then RMSE. Only each method's selected configuration is then
evaluated on the true dynamics, from the study's 256 evaluation starts (seed 1000). ``OUT/tuning.json``
holds every trial, and a rerun skips the trials it holds.

    python experiments/tune.py --run study/pendulum --out runs/tuning_pendulum [--scale 0.25]

``--run`` is a study's system folder (its data and learned model 0). ``--scale`` multiplies every
method's training steps, for a first look at a smaller budget; the record says which.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import contractlearn  # noqa: F401
from contractlearn._io import write_json
from contractlearn.contraction import PolicyConfig, train_policy
from contractlearn.controllers import PolicyController
from contractlearn.dynamics import DTYPE
from contractlearn.equilibrium import data_view
from contractlearn.evaluation import evaluate
from contractlearn.methods import CONTRACTION, CONTRACTION_RATE, NO_CONTRACTION, TRACKING_ONLY
from contractlearn.mpc import LQRTerminal, MPCConfig, MPCController, WeightTerminal
from contractlearn.study import RunFolder

SHARED = {"k": (40, 60), "tracking": ("final", "mean")}
POLICY_GRIDS = {
    CONTRACTION.name: (SHARED, {}),
    CONTRACTION_RATE.name: (SHARED, {}),
    NO_CONTRACTION.name: (SHARED, {}),
    TRACKING_ONLY.name: ({}, {"horizon": (40, 60), "discount": (0.95, 1.0)}),
}
OFFLINE_GRIDS = {"bc": {"steps": (2500, 5000), "learning_rate": (3e-4, 1e-3)},
                 "cql": {"steps": (2500, 5000), "conservative_weight": (1.0, 5.0)}}
MPC_GRID = [{"horizon": 10, "max_iter": 1, "terminal": "lqr"}, {"horizon": 20, "max_iter": 1, "terminal": "lqr"},
            {"horizon": 10, "max_iter": 3, "terminal": "lqr"}, {"horizon": 10, "max_iter": 1, "terminal": "weight"}]
METHODS = (*POLICY_GRIDS, "bc", "mpc")


def _grid(spec: dict) -> list[dict]:
    return [dict(zip(spec, values)) for values in itertools.product(*spec.values())]


def _policy_config(method: str, settings: dict, scale: float) -> PolicyConfig:
    from contractlearn.methods import REGISTRY

    outer, inner = POLICY_GRIDS[method]
    objective = REGISTRY[method].objective.replace(**{k: v for k, v in settings.items() if k in inner})
    return PolicyConfig(objective=objective, steps=max(1, round(2000 * scale)),
                        **{k: v for k, v in settings.items() if k in outer})


def _controller(method: str, settings: dict, view, model, ds, scale: float):
    """Train (or build) one configuration; returns its controller and its recorded settings."""
    if method in POLICY_GRIDS:
        cfg = _policy_config(method, settings, scale)
        return PolicyController(train_policy(view, model, ds.states, cfg).policy), cfg.to_json()
    if method == "mpc":
        terminal = LQRTerminal() if settings["terminal"] == "lqr" else WeightTerminal()
        cfg = MPCConfig(horizon=settings["horizon"], max_iter=settings["max_iter"], terminal=terminal)
        return MPCController.for_system(view, model, cfg), cfg.to_json()
    from contractlearn.offline_rl import BCConfig, CQLConfig, OfflineController, train_offline

    cls = BCConfig if method == "bc" else CQLConfig
    cfg = cls(**{**settings, "steps": max(1, round(settings["steps"] * scale))})
    return OfflineController(train_offline(ds, view, cfg).algo, view), cfg.to_json()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a study's system folder (STUDY/SYSTEM)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--scale", type=float, default=1.0, help="multiplies every method's training steps")
    a = p.parse_args(argv)
    run = RunFolder(a.run)
    system = run.load_system()
    ds = run.load_dataset(system)
    model = run.load_dynamics(system)
    view, estimate = data_view(system, model)
    # selection starts: the first states of the training episodes, on the learned model
    x0s = jnp.asarray(np.stack([x[0] for x, _ in ds.episodes()]), DTYPE)
    out = json.loads((a.out / "tuning.json").read_text()) if (a.out / "tuning.json").exists() else {"trials": []}
    out.update(system=system.name, scale=a.scale, selection_starts=int(x0s.shape[0]), u_ref_estimate=estimate.to_json())
    done = {(t["method"], json.dumps(t["settings"], sort_keys=True)) for t in out["trials"]}
    chosen = [m.strip() for m in a.methods.split(",") if m.strip()]
    grids = {**{m: _grid({**g[0], **g[1]}) for m, g in POLICY_GRIDS.items()}, "mpc": MPC_GRID,
             **{m: _grid(g) for m, g in OFFLINE_GRIDS.items()}}
    controllers = {}
    for method in chosen:
        for settings in grids[method]:
            if (method, json.dumps(settings, sort_keys=True)) in done:
                continue
            t0 = time.perf_counter()
            ctrl, cfg = _controller(method, settings, view, model, ds, a.scale)
            ev, _ = evaluate(view, ctrl, x0s=x0s, step=model)
            controllers[method, json.dumps(settings, sort_keys=True)] = ctrl
            out["trials"].append({"method": method, "settings": settings, "config": cfg,
                                  "on_learned_model": ev.summary(), "time_s": time.perf_counter() - t0})
            write_json(a.out / "tuning.json", out)
            print(method, settings, f"{ev.stabilized_fraction:.0%}", f"{ev.summary()['rmse_mean']:.4g}", flush=True)
    out["selected"] = {}
    for method in chosen:
        trials = [t for t in out["trials"] if t["method"] == method]
        best = max(trials, key=lambda t: (t["on_learned_model"]["stabilized_fraction"],
                                          -t["on_learned_model"]["rmse_mean"]))
        key = (method, json.dumps(best["settings"], sort_keys=True))
        ctrl = controllers.get(key) or _controller(method, best["settings"], view, model, ds, a.scale)[0]
        ev, _ = evaluate(system, ctrl, n_starts=256, seed=1000)  # the true dynamics: the winner only
        out["selected"][method] = {"settings": best["settings"], "on_learned_model": best["on_learned_model"],
                                   "on_true_dynamics": ev.summary()}
        write_json(a.out / "tuning.json", out)
        print("selected", method, best["settings"], f"{ev.stabilized_fraction:.0%}", f"{ev.summary()['rmse_mean']:.4g}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
