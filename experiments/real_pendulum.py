"""Real-robot data, as a new user brings it: a torque-limited pendulum from a simulator this project did
not write (tests/independent_sims.py), under a PD-plus-noise law, logged two ways:

- ``cos_sin``: observations (cos theta, sin theta, omega), with a card naming upright (1, 0, 0) as x_r;
- ``angle``: (theta wrapped to [-pi, pi), omega), with a card naming (0, 0) and ``angle_indices: [0]``.

About half of the episodes end upright; the rest swing and spin through +-pi. For each logging the
whole study runs in dataset-only mode (``reproduce --data --system card.json``: the simulator's
equations reach nothing), and then every trained policy is run on the simulator itself from 256
starts within 60 degrees of upright, at rest. The (cos, sin) policies read the simulator's
observations through :class:`contractlearn.circles.ObservationPolicy`.

    python experiments/real_pendulum.py --out runs/real_pendulum [--quick] [--tracking final] [--logging cos_sin]

writes OUT/results.json and prints the table of docs/results.md.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import independent_sims as sim  # noqa: E402

STARTS, STEPS, WITHIN = 256, 200, math.pi / 3


def cards():
    common = {"control_box": {"low": [-sim.MAX_TORQUE], "high": [sim.MAX_TORQUE]}, "u_ref": [0.0], "dt": sim.DT,
              "horizon": STEPS}
    speed = sim.MAX_SPEED + 0.5
    return {
        "cos_sin": {**common, "name": "pendulum_cos_sin", "state_box": {"low": [-1.05, -1.05, -speed],
                                                                        "high": [1.05, 1.05, speed]},
                    # X0 as the angle card's: cos theta >= cos 2.5 is |theta| <= 2.5 rad, and omega within +-1
                    "initial_box": {"low": [math.cos(2.5), -1.0, -1.0], "high": [1.0, 1.0, 1.0]},
                    "x_ref": [1.0, 0.0, 0.0], "circle_pairs": [[0, 1]]},
        "angle": {**common, "name": "pendulum_angle", "state_box": {"low": [-math.pi, -speed], "high": [math.pi, speed]},
                  "initial_box": {"low": [-2.5, -1.0], "high": [2.5, 1.0]}, "x_ref": [0.0, 0.0],
                  "angle_indices": [0]},
    }


def run_on_simulator(act, observe, seed=1):
    """Fraction of starts (theta0 uniform within 60 degrees of upright, at rest) that end upright: the
    last 20 steps' mean of ||(wrapped theta, omega)|| below 0.05."""
    rng = np.random.default_rng(seed)
    th = rng.uniform(-WITHIN, WITHIN, STARTS)
    om = np.zeros(STARTS)
    err = []
    for _ in range(STEPS):
        u = np.clip(np.asarray(act(observe(th, om)), np.float64)[:, 0], -sim.MAX_TORQUE, sim.MAX_TORQUE)
        om = np.clip(om + (3 * sim.G / (2 * sim.LENGTH) * np.sin(th) + 3.0 / (sim.MASS * sim.LENGTH**2) * u) * sim.DT,
                     -sim.MAX_SPEED, sim.MAX_SPEED)
        th = th + om * sim.DT
        err.append(np.hypot(sim._wrap(th), om))
    converged = np.mean(np.stack(err)[-20:], axis=0)
    return float(np.mean(converged < 0.05))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/real_pendulum"))
    ap.add_argument("--quick", action="store_true", help="the quick study's sizes (no rate variant)")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--tracking", choices=("final", "mean"), default=None,
                    help="passed to reproduce (default: reproduce's, the mean error on these cards' systems)")
    ap.add_argument("--logging", choices=("both", "cos_sin", "angle"), default="both", help="which logging to run")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    import jax
    import jax.numpy as jnp

    from contractlearn.circles import ObservationPolicy
    from contractlearn.study import RunFolder

    episodes = sim.torque_limited_pendulum(episodes=args.episodes, steps=STEPS, seed=0)
    results = {"episodes": args.episodes, "ended_upright": float(np.mean(
        [abs(sim._wrap(th[-1])) < 0.1 and abs(om[-1]) < 0.5 for th, om, _ in episodes]))}
    observe = {"cos_sin": lambda th, om: np.stack([np.cos(th), np.sin(th), om], 1),
               "angle": lambda th, om: np.stack([sim._wrap(th), om], 1)}
    for logging, card in cards().items():
        if args.logging not in ("both", logging):
            continue
        csv = sim.write_pendulum_csv(args.out / f"{logging}.csv", episodes, observation=logging)
        (args.out / f"{logging}_card.json").write_text(json.dumps(card, indent=1))
        study = args.out / f"study_{logging}"
        cmd = [sys.executable, "-m", "contractlearn.cli", "reproduce", "--data", str(csv), "--system",
               str(args.out / f"{logging}_card.json"), "--out", str(study), "--no-family", "--baselines", "mpc",
               "--scenarios", "none"]
        cmd += (["--tracking", args.tracking] if args.tracking else []) + (["--quick"] if args.quick else [])
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        doc = json.loads((study / "metrics.json").read_text())
        name, sysdoc = (next(iter(doc["systems"].items())) if "systems" in doc else (doc["system"], doc))
        folder = RunFolder(study / name)
        system = folder.load_system()
        dyn = json.loads((folder.dynamics() / "dynamics.json").read_text())
        row = {"test_mse": dyn["test_mse"], "on_learned_model": {m: r["stabilized_fraction"]
                                                                for m, r in sysdoc["methods"].items()},
               "on_simulator": {}}
        for method in sysdoc["methods"]:
            if method in ("mpc", "cql"):
                continue
            policy, _, _ = folder.load_policy(method, system)
            deployed = ObservationPolicy(policy, system.observation) if system.observation else policy
            act = jax.jit(jax.vmap(deployed))
            row["on_simulator"][method] = run_on_simulator(lambda o: act(jnp.asarray(o, jnp.float32)), observe[logging])
        results[logging] = row
        print(logging, json.dumps(row), flush=True)
    # the model on the raw (cos, sin, omega) observations, unconverted, for the test-MSE comparison
    from contractlearn.data import Dataset
    from contractlearn.dynamics import DynamicsConfig, fit_dynamics

    if args.logging == "both":
        steps = {"steps": 400} if args.quick else {}
        _, rep = fit_dynamics(Dataset.load(args.out / "cos_sin.csv"), config=DynamicsConfig(**steps))
        results["raw_cos_sin_test_mse"] = rep.test_mse
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
