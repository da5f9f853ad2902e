"""MPC on the learned model as a teacher, on the swing-up pendulum: does the teacher term let the
policies swing up where the model knows how?

Reads a study folder that ``experiments/real_pendulum.py --robot swing_up`` wrote (its data, model 0
and each policy's settings), makes the teacher (:func:`contractlearn.teacher.mpc_teacher`: MPC's closed
loops on the learned model from 256 starts in the card's X0, those that reach x_r), retrains the paper
loss, the rate variant and the paper's ablation with ``teacher_weight`` and the same seed and settings
otherwise, and runs each on the simulator from the same 256 starts as the study's policies.

    python experiments/swing_teacher.py --run /tmp/swing0/study_cos_sin/pendulum_cos_sin [--weight 1.0]
        [--rate-weight 1.0] [--rate-margin M] [--steps N] [--tag TAG]

``--rate-weight`` scales the rate variant's hinge against L_tr and the teacher term. Each policy with a
metric also gets rho at every data state (the study's training and held-out episodes) and at the states
of the data's episodes that end upright ("where the policy must succeed"). Writes
RUN/../teacher_WEIGHT[_TAG].json. The learned methods see the data, the learned model and the card only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import real_pendulum  # noqa: E402

METHODS = ("contraction", "contraction_rate", "no_contraction")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="the swing-up study's system folder")
    ap.add_argument("--weight", type=float, default=1.0, help="teacher_weight")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--rate-weight", type=float, default=1.0, help="the rate variant's penalty_weight")
    ap.add_argument("--rate-margin", type=float, default=None, help="the rate variant's margin (default: the study's)")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the study's)")
    ap.add_argument("--tag", default="", help="a suffix for the output file")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a PolicyConfig field of the retrained policies, as JSON (e.g. w_lb=0.02); repeatable")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import dataclasses

    import contractlearn as cl
    from contractlearn.contraction import closed_loop, contraction_rates
    from contractlearn.scaling import StateScaling
    from contractlearn.circles import ObservationPolicy
    from contractlearn.policy_training import PolicyConfig
    from contractlearn.study import RunFolder
    from contractlearn.teacher import mpc_teacher

    folder = RunFolder(args.run)
    system = folder.load_system()
    model = folder.load_dynamics(system)
    view, _ = cl.data_view(system, model)
    ds = folder.load_dataset(system)
    train, *held_out = ds.split(seed=0)
    states = train.states  # the training episodes, as the study's policies saw
    data_states = np.concatenate([train.states] + [part.states for part in held_out])
    # the episodes that end upright: (cos, sin) in angle coordinates, theta = 0 upright
    upright = [x[:-1] for x, _ in ds.episodes() if abs(float(x[-1, 0])) < 0.1 and abs(float(x[-1, -1])) < 0.5]
    success_states = np.concatenate(upright) if upright else data_states[:0]
    scaling = StateScaling.from_box(system.state_box)
    t0 = time.perf_counter()
    teacher = mpc_teacher(view, model, starts=256)
    out = {"run": str(args.run), "weight": args.weight, "teacher": {"converged": teacher.converged,
                                                                    "states": len(teacher.states),
                                                                    "seconds": time.perf_counter() - t0},
           "on_simulator": {}, "rho_lt_1_sampled": {}}
    print(json.dumps(out["teacher"]), flush=True)
    observe = lambda th, om: np.stack([np.cos(th), np.sin(th), om], 1)  # noqa: E731
    for method in args.methods.split(","):
        header = json.loads((folder.path / f"policy_{method}_0" / "policy.json").read_text())
        cfg = PolicyConfig.from_json(header["config"]).replace(teacher_weight=args.weight)
        if args.steps:
            cfg = cfg.replace(steps=args.steps)
        for item in args.set:
            field, value = item.split("=", 1)
            cfg = cfg.replace(**{field: json.loads(value)})
        if cfg.objective.kind == "rate":
            margin = cfg.objective.margin if args.rate_margin is None else args.rate_margin
            cfg = cfg.replace(objective=dataclasses.replace(cfg.objective, penalty_weight=args.rate_weight,
                                                            margin=margin))
        t0 = time.perf_counter()
        res = cl.train_policy(view, model, states, cfg, teacher=teacher)
        deployed = ObservationPolicy(res.policy, system.observation) if system.observation else res.policy
        act = jax.jit(jax.vmap(deployed))
        row = real_pendulum.run_swing_up(lambda o: act(jnp.asarray(o, jnp.float32)), observe)
        row["train_s"] = time.perf_counter() - t0
        row["last_log"] = {k: float(v) for k, v in res.log[-1].items()}
        if res.metric is not None:
            rho = jax.jit(lambda p: contraction_rates(res.metric, closed_loop(model, res.policy), scaling, p))
            row["rho_lt_1_data"] = float(np.mean(np.asarray(rho(jnp.asarray(data_states, jnp.float32))) < 1))
            row["rho_lt_1_upright_episodes"] = float(np.mean(np.asarray(rho(jnp.asarray(success_states,
                                                                                         jnp.float32))) < 1))
        out["on_simulator"][method] = row
        print(method, json.dumps(row), flush=True)
    out["rate_weight"], out["rate_margin"], out["steps"], out["set"] = (args.rate_weight, args.rate_margin, args.steps,
                                                                       args.set)
    path = args.run.parent.parent / f"teacher_{args.weight:g}{'_' + args.tag if args.tag else ''}.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
