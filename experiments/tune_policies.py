"""Equal-budget tuning of the contraction policy, the paper's ablation and the tracking-only policy.

Each method gets the same number of configurations (a 2 x 2 grid), the same steps, data and model:
the paper loss and its ablation over the same two settings (k and the form of L_tr), the tracking-only
policy over its own two (horizon and discount). Training sees the system's data view only (the boxes,
and u_r estimated from the learned model: ``contractlearn.equilibrium.data_view``), never its vector
field or its true u_r. A configuration is *selected on the learned model only*: closed loop from
64 starts in X0 (seed 5000, not the evaluation seed), ranked by stabilised fraction and then RMSE.
Only the selected configuration of each method is then evaluated on the true dynamics (256 starts,
the study's evaluation seed). Results go to ``OUT/tuning.json``.

    python experiments/tune_policies.py --system drone --data runs/drone/data --dynamics runs/drone/dynamics_0 --out runs/tuning
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import contractlearn  # noqa: F401
from contractlearn._io import write_json
from contractlearn.contraction import PolicyConfig, train_policy
from contractlearn.equilibrium import data_view
from contractlearn.methods import CONTRACTION, NO_CONTRACTION, TRACKING_ONLY
from contractlearn.controllers import PolicyController
from contractlearn.data import Dataset
from contractlearn.dynamics import LearnedDynamics
from contractlearn.evaluation import evaluate
from contractlearn.policy import load_policy, save_policy
from contractlearn.systems import make_system

# (method, settings of PolicyConfig, settings of the objective)
GRIDS = {
    CONTRACTION.name: ({"k": (40, 60), "tracking": ("final", "mean")}, {}),
    NO_CONTRACTION.name: ({"k": (40, 60), "tracking": ("final", "mean")}, {}),
    TRACKING_ONLY.name: ({}, {"horizon": (40, 60), "discount": (0.95, 1.0)}),
}
OBJECTIVES = {m.name: m.objective for m in (CONTRACTION, NO_CONTRACTION, TRACKING_ONLY)}


def _config(method: str, steps: int, settings: dict) -> PolicyConfig:
    outer, inner = GRIDS[method]
    objective = OBJECTIVES[method].replace(**{k: v for k, v in settings.items() if k in inner})
    return PolicyConfig(objective=objective, steps=steps, **{k: v for k, v in settings.items() if k in outer})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--system", required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--dynamics", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=2000)
    a = p.parse_args(argv)
    system = make_system(a.system)
    ds = Dataset.load(a.data, system=system)
    model = LearnedDynamics.load(a.dynamics / "model", n=system.n, m=system.m)
    # what training sees of the system: its card and u_r estimated from the model (the true system
    # only generated the data and evaluates the selected configurations below)
    view, _ = data_view(system, model)
    out = json.loads((a.out / "tuning.json").read_text()) if (a.out / "tuning.json").exists() else {"trials": []}
    done = {json.dumps(t["config"], sort_keys=True) for t in out["trials"]}
    for method, (outer, inner) in GRIDS.items():
        grid = {**outer, **inner}
        for values in itertools.product(*grid.values()):
            cfg = _config(method, a.steps, dict(zip(grid, values)))
            if json.dumps(cfg.to_json(), sort_keys=True) in done:
                continue
            t0 = time.perf_counter()
            res = train_policy(view, model, ds.states, cfg)
            folder = a.out / f"trial_{len(out['trials'])}"
            save_policy(folder / "policy", res.policy, res.metric, view, {"config": cfg.to_json()})
            ev, _ = evaluate(view, PolicyController(res.policy), n_starts=64, seed=5000, step=lambda x, u: model(x, u))
            out["trials"].append({"method": method, "config": cfg.to_json(), "settings": dict(zip(grid, values)),
                                  "folder": folder.name,
                                  "on_learned_model": ev.summary(), "train_time_s": time.perf_counter() - t0})
            write_json(a.out / "tuning.json", out)
            print(method, dict(zip(grid, values)), ev.summary()["stabilized_fraction"], ev.summary()["rmse_mean"], flush=True)
    out["selected"] = {}
    for method in GRIDS:
        trials = [t for t in out["trials"] if t["method"] == method]
        best = max(trials, key=lambda t: (t["on_learned_model"]["stabilized_fraction"], -t["on_learned_model"]["rmse_mean"]))
        pol, _, _ = load_policy(a.out / best["folder"] / "policy", view)
        ev, _ = evaluate(system, PolicyController(pol), n_starts=256, seed=1000)
        out["selected"][method] = {"settings": best["settings"], "on_true_dynamics": ev.summary()}
        write_json(a.out / "tuning.json", out)
        print("selected", method, best["settings"], ev.summary(), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
