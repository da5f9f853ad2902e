"""Train a contraction policy shaped for sound verification on a run folder's data and model, and save
it beside the study's policies so that ``contractlearn verify --policy NAME`` finds it.

    python experiments/verifiable.py --run STUDY/pendulum --name cegis_const [--metric-constant]
        [--policy-width 128] [--metric-width 128] [--margin 0.02] [--region-points 64] [--region x0|x0_ball]
        [--steps 2000]

The networks of the paper's method (Theta(x) and u(x), two layers of 128) are hard to bound over boxes
of X0's scale: the image metric Theta(g(x)) is enclosed 5 to 13 times wider than its sampled spread
(docs/certificate.md). This trains the rate variant (counterexample-guided by default) with the
settings given, on the learned model only, and writes ``policy_NAME_0/policy.{eqx,json}`` and
``train.jsonl`` into the run folder.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--metric-constant", action="store_true")
    p.add_argument("--policy-width", type=int, default=128)
    p.add_argument("--policy-depth", type=int, default=2)
    p.add_argument("--metric-width", type=int, default=128)
    p.add_argument("--margin", type=float, default=0.02)
    p.add_argument("--region-points", type=int, default=64)
    p.add_argument("--region", choices=("x0", "x0_ball"), default="x0",
                   help="where the counterexample search starts: X0, or the metric ball about x_r that holds X0")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--models", default="0", help="the folder's models to train on, comma-separated "
                                               "(0, verifiable); more than one: an ensemble, the first named "
                                               "in the policy's header")
    a = p.parse_args()

    import contractlearn  # noqa: F401
    from contractlearn.console import console
    from contractlearn.contraction import PolicyConfig, RateLoss, default_tracking, train_policy
    from contractlearn.equilibrium import data_view
    from contractlearn.policy import save_policy
    from contractlearn.study import RunFolder

    folder = RunFolder(a.run)
    system = folder.load_system()
    names = [int(m) if m.isdigit() else m for m in a.models.split(",")]
    models = tuple(folder.load_dynamics(system, m) for m in names)
    model = models[0] if len(models) == 1 else models
    states = folder.load_dataset(system).states
    view, estimate = data_view(system, models[0], seed=a.seed)
    cfg = PolicyConfig(objective=RateLoss(margin=a.margin, region_points=a.region_points, region=a.region), steps=a.steps,
                       policy_width=a.policy_width, policy_depth=a.policy_depth, metric_width=a.metric_width,
                       metric_constant=a.metric_constant, seed=a.seed, tracking=default_tracking(system.name))
    out = folder.policy(a.name)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = train_policy(view, model, states, cfg, checkpoint_dir=out,
                       progress=lambda s, t, i: console.print(f"{s}/{t} " + ", ".join(f"{k} {v:.4g}" for k, v in i.items()))
                       if s % 500 == 0 else None)
    save_policy(out / "policy", res.policy, res.metric, system, {"config": res.config.to_json(),
                                                                "dynamics": str(folder.dynamics(names[0])),
                                                                "model": names[0]})
    console.print(f"wrote {out / 'policy.eqx'} ({res.train_time_s:.1f} s training, {time.perf_counter() - t0:.1f} s)")
