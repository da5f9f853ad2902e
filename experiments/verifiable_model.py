"""Fit a candidate learned model on a run folder's data and make a new run folder around it, so that
``experiments/verifiable.py`` and ``contractlearn verify --dynamics learned`` work on that model.

    python experiments/verifiable_model.py --run STUDY/pendulum --out DIR/w64d2tanh \
        --width 64 --depth 2 --activation tanh [--steps 3000] [--weight-decay 0]

DIR/w64d2tanh gets the run's system.json and data (copied), and dynamics_0 holds the candidate. The
candidate is fitted with the run's model settings and data split, only the options given changed; its
test MSE and the run's own model's go to ``DIR/w64d2tanh/candidate.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--width", type=int)
    p.add_argument("--depth", type=int)
    p.add_argument("--activation", choices=("silu", "tanh", "relu"))
    p.add_argument("--steps", type=int)
    p.add_argument("--weight-decay", type=float)
    a = p.parse_args()

    import contractlearn  # noqa: F401
    from contractlearn.console import console
    from contractlearn.dynamics import DynamicsConfig, fit_dynamics
    from contractlearn.study import RunFolder

    run = RunFolder(a.run)
    base_report = json.loads((run.dynamics(0) / "dynamics.json").read_text())
    changes = {k: v for k, v in dict(width=a.width, depth=a.depth, activation=a.activation, steps=a.steps,
                                       weight_decay=a.weight_decay).items() if v is not None}
    config = DynamicsConfig(**base_report["config"]).replace(**changes)
    if a.out.exists():
        raise SystemExit(f"{a.out} exists; choose a new folder")
    a.out.mkdir(parents=True)
    shutil.copy2(run.system_file, a.out / "system.json")
    shutil.copytree(run.data, a.out / "data")
    out = RunFolder(a.out)
    system = out.load_system()
    model, rep = fit_dynamics(out.load_dataset(system), angle_indices=system.angle_indices, config=config,
                              checkpoint_dir=out.dynamics(0),
                              progress=lambda s, t, i: console.print(f"{s}/{t} " + ", ".join(f"{k} {v:.4g}" for k, v in i.items())))
    model.save(out.dynamics(0) / "model", system=system.name)
    (out.dynamics(0) / "dynamics.json").write_text(json.dumps(rep.to_json(), indent=2))
    summary = {"candidate": changes, "test_mse": rep.test_mse, "run_test_mse": base_report["test_mse"],
               "ratio": rep.test_mse / base_report["test_mse"], "train_time_s": rep.train_time_s,
               "rollout_error": rep.rollout_error, "run_rollout_error": base_report["rollout_error"]}
    (a.out / "candidate.json").write_text(json.dumps(summary, indent=2))
    console.print(json.dumps(summary, indent=2))
