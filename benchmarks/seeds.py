"""Seeds as a batch dimension: K seeds of drone policy training, vmapped in one jitted step, against
one seed, side by side in one run; and the share of the machine's matmul limit that each step reaches.

    python -m benchmarks.seeds [--seeds 5] [--steps 400] [--loss paper] [--run STUDY/drone]   # benchmarks/seeds.json

Every seed here trains on the same learned model and data (the benchmark's cached drone model): the
cost of a step depends on the shapes, not on the values. In a study each seed has its own.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from . import ratios
from .flops import flops
from .stages import _Clock, _drone_data, _drone_model, _peak_mib

ROOT = Path(__file__).resolve().parent


def _step_flops(system, model, states, config, k: int) -> float:
    """XLA's count of the floating-point operations of one (vmapped) optimiser step."""
    import equinox as eqx
    import jax.numpy as jnp

    from contractlearn.policy_training import _initial_state, _optimiser, _step_function
    from contractlearn.dynamics import DTYPE
    from contractlearn.training import stack_runs

    config = config.resolved(system.dt)  # the horizons in steps, as train_policy records them (lax.scan needs k)
    opt = _optimiser(config)
    batch = min(config.batch_size, len(states))
    data = jnp.asarray(states, DTYPE)
    if k == 1:
        state, kloop = _initial_state(system, config, opt)
        step, args = _step_function(system, config, opt, batch), (state, model, data, len(states), kloop)
    else:
        starts = [_initial_state(system, config.replace(seed=s), opt) for s in range(k)]
        step = eqx.filter_vmap(_step_function(system, config, opt, batch))
        args = (stack_runs([s for s, _ in starts]), stack_runs([model] * k), jnp.stack([data] * k),
                jnp.full((k,), len(states)), jnp.stack([kl for _, kl in starts]))
    # every iteration of the step's own loops (the k-step rollout, the chunked rates): XLA's cost
    # analysis alone counts a loop's body once, which put the step at a seventh of the matmul limit
    return flops(step, *args)


def run(seeds: int, steps: int, loss: str, work: Path, folder: Path | None = None, quick: bool = False) -> dict:
    from contractlearn.contraction import PolicyConfig, train_policy
    from contractlearn.policy_seeds import train_policies
    from contractlearn.methods import LOSSES
    from contractlearn.systems import Drone

    system = Drone()
    if folder is not None:  # a drone study's system folder: its data and model 0
        from contractlearn.study import RunFolder

        run_folder = RunFolder(folder)
        ds, model = run_folder.load_dataset(system), run_folder.load_dynamics(system)
    else:
        ds, model = _drone_data(work, quick), _drone_model(work, quick)
    cfg = PolicyConfig(objective=LOSSES[loss].objective, steps=steps, log_every=min(50, max(1, steps // 4)),
                       checkpoint_every=10**9)
    peak = ratios.matmul_peak()["jax_flops_per_s"]
    out = {"command": f"python -m benchmarks.seeds --seeds {seeds} --steps {steps} --loss {loss}", "loss": loss,
           "steps": steps, "seeds": seeds, "matmul_peak_flops_per_s": peak, "runs": {}}
    for k in (1, seeds, 1):  # one seed before and after the batch: the machine's drift shows
        clock = _Clock()
        t0 = time.perf_counter()
        if k == 1:
            train_policy(system, model, ds.states, cfg, progress=clock)
        else:
            train_policies(system, [model] * k, [ds.states] * k, cfg, seeds=list(range(k)), progress=clock)
        r = clock.rates()
        ms = 1e3 / r["median_rate"]
        flops = _step_flops(system, model, ds.states, cfg, k)
        row = {"wall_s": time.perf_counter() - t0, "ms_per_step": ms, "compile_s": r["compile_s"],
               "step_flops": flops, "percent_of_matmul_peak": 100.0 * flops / (ms / 1e3) / peak}
        out["runs"].setdefault(str(k), []).append(row)
        print(json.dumps({k: row}), flush=True)
    one = sorted(r["ms_per_step"] for r in out["runs"]["1"])
    batch = out["runs"][str(seeds)][0]["ms_per_step"]
    out["ratio_batch_over_one_seed"] = batch / (sum(one) / len(one))
    out["target"] = "at most 2x one seed's time per step"
    out["peak_mib"] = _peak_mib()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.seeds", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--loss", default="paper")
    p.add_argument("--work", type=Path, default=ROOT / ".work")
    p.add_argument("--run", type=Path, default=None, help="a drone study's system folder (STUDY/drone): its data "
                                                         "and model 0 instead of the benchmark's own")
    p.add_argument("--out", type=Path, default=ROOT / "seeds.json")
    p.add_argument("--quick", action="store_true", help="a check that it runs: 2 seeds, 20 steps, the quick drone")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.steps = 2, 20
    a.work.mkdir(parents=True, exist_ok=True)
    result = {"machine": __import__("benchmarks.__main__", fromlist=["machine"]).machine(),
              "date": time.strftime("%Y-%m-%d %H:%M:%S"), **run(a.seeds, a.steps, a.loss, a.work, a.run, a.quick)}
    from contractlearn._io import write_json

    write_json(a.out, result)
    print(json.dumps({"ratio_batch_over_one_seed": result["ratio_batch_over_one_seed"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
