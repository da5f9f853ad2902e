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
    python experiments/real_pendulum.py --robot swing_up --out runs/swing_up --logging cos_sin [--seed S]
        [--teacher-weight W] [--policy-steps N] [--metric-gamma G] [--evaluate-only]

writes OUT/results.json and prints the table of docs/results.md. Each policy runs on the simulator twice:
as contractlearn loads it, and as a user deploys it (``contractlearn export``, then the exported NumPy
file alone, reading the robot's observations).

``--robot swing_up`` is the weaker actuator (1.7, tests/independent_sims.py): it holds the arm only
within 19.9 degrees of upright, a third of X0's 60, so a policy must swing away and back. Its data are
100 episodes of the PD-plus-noise law from X0 (about half end upright), and the evaluation runs 256
starts from X0 with nonzero velocities (omega within +-1), by their initial angle.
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


def cards(max_torque=sim.MAX_TORQUE):
    common = {"control_box": {"low": [-max_torque], "high": [max_torque]}, "u_ref": [0.0], "dt": sim.DT,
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
        th, om = sim.pendulum_step(th, om, np.asarray(act(observe(th, om)), np.float64)[:, 0])
        err.append(np.hypot(sim._wrap(th), om))
    converged = np.mean(np.stack(err)[-20:], axis=0)
    return float(np.mean(converged < 0.05))


#: The swing-up robot's results by initial angle (degrees from upright)
ANGLE_BINS = ((0, 20), (20, 34), (34, 46), (46, 61))


def run_swing_up(act, observe):
    """Fraction of :func:`sim.swing_up_starts` brought upright by ``act`` on the weak simulator, overall and
    by initial angle (:data:`ANGLE_BINS`), with the simulator's own success criterion (:func:`sim.stabilised`)."""
    th, om = sim.swing_up_starts(STARTS)
    ok = sim.stabilised(lambda t, o: np.asarray(act(observe(t, o)), np.float64)[:, 0], th, om, STEPS)
    deg = np.degrees(np.abs(th))
    return {"all": float(ok.mean()), **{f"{a}-{b} deg": float(ok[(deg >= a) & (deg < b)].mean()) for a, b in ANGLE_BINS}}


def load_exported(path):
    """The exported NumPy policy, loaded from the file ``export`` copied beside it (no contractlearn)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("policy_numpy", Path(path).parent / "policy_numpy.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.load(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/real_pendulum"))
    ap.add_argument("--quick", action="store_true", help="the quick study's sizes (no rate variant)")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--tracking", choices=("final", "mean"), default=None,
                    help="passed to reproduce (default: reproduce's, the mean error on these cards' systems)")
    ap.add_argument("--logging", choices=("both", "cos_sin", "angle"), default="both", help="which logging to run")
    ap.add_argument("--robot", choices=("strong", "swing_up"), default="strong",
                    help="strong: the 4.5 actuator, which holds every start; swing_up: 1.7, which holds within 19.9 deg")
    ap.add_argument("--seed", type=int, default=0, help="passed to reproduce: the training seed")
    ap.add_argument("--teacher-weight", type=float, default=0.0,
                    help="passed to reproduce: MPC on the learned model as every policy's teacher (0: none)")
    ap.add_argument("--policy-steps", type=int, default=None, help="passed to reproduce: every policy's training steps")
    ap.add_argument("--metric-gamma", type=float, default=None, help="passed to reproduce: the metrics' bound gamma")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="skip the study: evaluate (and export) the policies of an earlier run in OUT")
    args = ap.parse_args(argv)
    swing = args.robot == "swing_up"
    args.out.mkdir(parents=True, exist_ok=True)

    import jax
    import jax.numpy as jnp

    from contractlearn.circles import ObservationPolicy
    from contractlearn.study import RunFolder

    episodes = (sim.swing_up_pendulum(episodes=100, steps=STEPS) if swing else
                sim.torque_limited_pendulum(episodes=args.episodes, steps=STEPS, seed=0))
    results = {"robot": args.robot, "episodes": len(episodes), "ended_upright": float(np.mean(
        [abs(sim._wrap(th[-1])) < 0.1 and abs(om[-1]) < 0.5 for th, om, _ in episodes]))}
    observe = {"cos_sin": lambda th, om: np.stack([np.cos(th), np.sin(th), om], 1),
               "angle": lambda th, om: np.stack([sim._wrap(th), om], 1)}
    for logging, card in cards(sim.WEAK_TORQUE if swing else sim.MAX_TORQUE).items():
        if swing:  # X0 of the swing-up robot: within 60 degrees, omega within +-1
            card["initial_box"] = ({"low": [math.cos(sim.WITHIN), -math.sin(sim.WITHIN), -1.0], "high": [1.0, math.sin(sim.WITHIN), 1.0]}
                                   if logging == "cos_sin" else {"low": [-sim.WITHIN, -1.0], "high": [sim.WITHIN, 1.0]})
        if args.logging not in ("both", logging):
            continue
        csv = sim.write_pendulum_csv(args.out / f"{logging}.csv", episodes, observation=logging)
        (args.out / f"{logging}_card.json").write_text(json.dumps(card, indent=1))
        study = args.out / f"study_{logging}"
        cmd = [sys.executable, "-m", "contractlearn.cli", "reproduce", "--data", str(csv), "--system",
               str(args.out / f"{logging}_card.json"), "--out", str(study), "--no-family", "--baselines", "mpc",
               "--scenarios", "none", "--seed", str(args.seed), "--teacher-weight", str(args.teacher_weight)]
        cmd += (["--tracking", args.tracking] if args.tracking else []) + (["--quick"] if args.quick else [])
        cmd += ["--policy-steps", str(args.policy_steps)] if args.policy_steps else []
        cmd += ["--metric-gamma", str(args.metric_gamma)] if args.metric_gamma else []
        print("$", " ".join(cmd), flush=True)
        if not args.evaluate_only:
            subprocess.run(cmd, check=True)
        doc = json.loads((study / "metrics.json").read_text())
        name, sysdoc = (next(iter(doc["systems"].items())) if "systems" in doc else (doc["system"], doc))
        folder = RunFolder(study / name)
        system = folder.load_system()
        dyn = json.loads((folder.dynamics() / "dynamics.json").read_text())
        row = {"test_mse": dyn["test_mse"], "on_learned_model": {m: r["stabilized_fraction"]
                                                                for m, r in sysdoc["methods"].items()},
               "rho_lt_1_on_data": {m: r.get("rho_lt_1_fraction") for m, r in sysdoc["methods"].items()
                                    if r.get("rho_lt_1_fraction") is not None},
               "on_simulator": {}, "exported_on_simulator": {}}
        run = run_swing_up if swing else run_on_simulator
        for method in sysdoc["methods"]:
            if method in ("mpc", "cql"):
                continue
            policy, _, _ = folder.load_policy(method, system)
            deployed = ObservationPolicy(policy, system.observation) if system.observation else policy
            act = jax.jit(jax.vmap(deployed))
            row["on_simulator"][method] = run(lambda o: act(jnp.asarray(o, jnp.float32)), observe[logging])
            # as a user deploys it: `contractlearn export`, then the NumPy file alone, reading observations
            target = study / "export" / method
            subprocess.run([sys.executable, "-m", "contractlearn.cli", "export", "--run", str(folder.path),
                            "--method", method, "--out", str(target)], check=True)
            exported = load_exported(target / "policy.npz")
            row["exported_on_simulator"][method] = run(exported, observe[logging])
        results[logging] = row
        print(logging, json.dumps(row), flush=True)
    # the model on the raw (cos, sin, omega) observations, unconverted, for the test-MSE comparison
    from contractlearn.data import Dataset
    from contractlearn.dynamics import DynamicsConfig, fit_dynamics

    if args.logging == "both" and not swing:
        steps = {"steps": 400} if args.quick else {}
        _, rep = fit_dynamics(Dataset.load(args.out / "cos_sin.csv"), config=DynamicsConfig(**steps))
        results["raw_cos_sin_test_mse"] = rep.test_mse
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
