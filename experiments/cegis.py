"""Counterexample-guided training against the plain rate variant, on one system's run folder.

    python experiments/cegis.py --run STUDY/pendulum --policies contraction_rate:DIR contraction_cegis:DIR \
        [--boxes 20000] [--out results.json]

Each DIR is a ``contractlearn train`` output folder (policy.eqx, policy.json, train.jsonl) trained on the
run's data and model (time each `train` to compare at equal training time). For each: the share of 4096 uniform states of X0 where rho < 1
on the learned and on the true closed loop (sampled); tracking on the true dynamics from the study's
256 starts (stabilised share, mean RMSE, median converged error); and ``verify`` on the learned loop (the default
bound, ``--boxes`` boxes of branch and bound): the verified share of X0, the largest
verified box centred at x_r, the verified volume (the larger of the two, as a share of X0's) and the guaranteed
starts. Writes one JSON file.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--policies", nargs="+", required=True, help="NAME:DIR pairs")
    p.add_argument("--boxes", type=int, default=20_000)
    p.add_argument("--out", type=Path, default=Path("cegis.json"))
    p.add_argument("--no-verify", action="store_true", help="only the sampled rates and the tracking")
    a = p.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    import contractlearn  # noqa: F401
    from contractlearn._io import write_json
    from contractlearn.contraction import contraction_rates
    from contractlearn.controllers import PolicyController
    from contractlearn.evaluation import evaluate
    from contractlearn.policy import load_policy
    from contractlearn.study import RunFolder
    from contractlearn.verify.verify import VerifyConfig, verify_policy

    folder = RunFolder(a.run)
    system = folder.load_system()
    model = folder.load_dynamics(system)
    x0s = system.sample_initial(jax.random.PRNGKey(1), 4096)
    rows = {}
    for spec in a.policies:
        name, path = spec.split(":", 1)
        pol, met, _ = load_policy(Path(path) / "policy", system)
        row = {"dir": path}
        ev, _ = evaluate(system, PolicyController(pol), n_starts=256, seed=0)  # the study's 256 starts
        summary = ev.summary()
        row.update(stabilized_fraction=summary["stabilized_fraction"], rmse_mean=summary["rmse_mean"],
                   converged_error_median=float(np.median(ev.converged_error)))
        for dyn, step in (("learned", lambda x: model(x, pol(x))),
                          ("true", lambda x: system.step(x, pol(x).astype(x.dtype)))):
            rho = contraction_rates(met, step, met.scaling, x0s.astype(jnp.float32))
            row[f"sampled_rho_lt_1_{dyn}"] = float(np.mean(np.asarray(rho) < 1.0))
        if a.no_verify:
            rows[name] = row
            print(name, json.dumps(row), flush=True)
            continue
        t0 = time.perf_counter()
        result, _ = verify_policy(system, model, pol, met, dynamics="learned",
                                  config=VerifyConfig(boxes=a.boxes, x0_ball=False))
        basin = result.guaranteed_starts
        # the verified volume, as a share of X0's: the verified leaves of the search, or the centred box
        # z_r +- s h verified whole (s^n of X0's volume), whichever is larger; both are verified sets
        centred_volume = result.largest_centred_box ** system.n
        row.update(verified_fraction=result.verified_fraction, falsified_fraction=result.falsified_fraction,
                   largest_centred_box=result.largest_centred_box, centred_box_volume_fraction=centred_volume,
                   verified_volume_fraction=max(result.verified_fraction, centred_volume),
                   guaranteed_box=None if basin is None else basin["box_fraction"],
                   guaranteed_volume_fraction=None if basin is None else basin["volume_fraction"],
                   boxes=result.boxes, verify_s=time.perf_counter() - t0)
        rows[name] = row
        print(name, json.dumps(row), flush=True)
    write_json(a.out, {"run": str(a.run), "boxes": a.boxes, "policies": rows})
