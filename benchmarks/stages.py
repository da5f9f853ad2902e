"""The benchmark stages. ``python -m benchmarks.stages NAME --work DIR`` prints one JSON line.

Timings come from the stages' own progress callbacks: the first interval holds the compilation, the
median of the later intervals is the steady rate, and compile time = first interval - median interval.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import contractlearn  # noqa: F401  (float64 on, as in every real run)


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Clock:
    """Collects the time of every progress callback."""

    def __init__(self):
        self.marks = [time.perf_counter()]
        self.counts = [0]

    def __call__(self, done, *_):
        self.marks.append(time.perf_counter())
        self.counts.append(int(done))

    def rates(self):
        dts = [b - a for a, b in zip(self.marks[:-1], self.marks[1:])]
        dn = [b - a for a, b in zip(self.counts[:-1], self.counts[1:])]
        steady = [n / t for n, t in zip(dn[1:], dts[1:]) if t > 0 and n > 0]
        per_unit = statistics.median(t / n for n, t in zip(dn[1:], dts[1:]) if n > 0) if steady else float("nan")
        return {
            "median_rate": statistics.median(steady) if steady else float("nan"),
            "compile_s": max(0.0, dts[0] - per_unit * dn[0]) if steady and dn[0] else float("nan"),
            "intervals": len(dts),
            "total_s": self.marks[-1] - self.marks[0],
        }


def _drone_data(work: Path, quick: bool):
    from contractlearn.data import Dataset
    from contractlearn.data.generate import ILQRDataConfig, generate_dataset
    from contractlearn.systems import Drone

    folder = work / ("drone_data_quick" if quick else "drone_data")
    if (folder / "dataset.npz").exists():
        return Dataset.load(folder)
    ds = generate_dataset(Drone(), ILQRDataConfig(episodes=24 if quick else 200, seed=0))
    ds.save(folder)
    return ds


def _drone_model(work: Path, quick: bool):
    from contractlearn.dynamics import DynamicsConfig, LearnedDynamics, fit_dynamics
    from contractlearn.systems import Drone

    path = work / ("drone_model_quick" if quick else "drone_model") / "model"
    if path.with_suffix(".json").exists():
        return LearnedDynamics.load(path)
    sys_ = Drone()
    cfg = DynamicsConfig(steps=300) if quick else DynamicsConfig()
    model, _ = fit_dynamics(_drone_data(work, quick), angle_indices=sys_.angle_indices, config=cfg)
    model.save(path, system="drone")
    return model


def ilqr(work: Path, quick: bool) -> dict:
    from contractlearn.data.generate import ILQRDataConfig, generate_dataset
    from contractlearn.systems import Drone

    clock = _Clock()
    episodes = 64 if quick else 160
    ds = generate_dataset(Drone(), ILQRDataConfig(episodes=episodes, seed=1), progress=clock)
    r = clock.rates()
    return {"system": "drone", "episodes": episodes, "solves_per_s": r["median_rate"], "compile_s": r["compile_s"],
            "wall_s": r["total_s"], "reached_fraction": ds.info["reached_fraction"], "peak_mib": _peak_mib()}


def dynamics(work: Path, quick: bool) -> dict:
    from contractlearn.dynamics import DynamicsConfig, fit_dynamics
    from contractlearn.systems import Drone

    ds = _drone_data(work, quick)
    cfg = DynamicsConfig(steps=750 if quick else 3000, eval_every=250, patience=10**6)
    clock = _Clock()
    _, report = fit_dynamics(ds, angle_indices=Drone.angle_indices, config=cfg, progress=clock)
    r = clock.rates()
    per_step = cfg.batch_size * cfg.horizon  # window transitions per Adam step
    return {"system": "drone", "steps": cfg.steps, "batch": cfg.batch_size, "horizon": cfg.horizon,
            "samples_per_s": r["median_rate"] * per_step, "steps_per_s": r["median_rate"], "compile_s": r["compile_s"],
            "test_mse": report.test_mse, "peak_mib": _peak_mib()}


def policy(work: Path, quick: bool, loss: str = "paper") -> dict:
    from contractlearn.contraction import PolicyConfig, train_policy
    from contractlearn.methods import LOSSES
    from contractlearn.systems import Drone

    ds = _drone_data(work, quick)
    model = _drone_model(work, quick)
    cfg = PolicyConfig(objective=LOSSES[loss].objective, steps=300 if quick else 800, log_every=100,
                       checkpoint_every=10**9)
    clock = _Clock()
    train_policy(Drone(), model, ds.states, cfg, progress=clock)
    r = clock.rates()
    k = cfg.resolved(Drone().dt).k
    return {"system": "drone", "loss": loss, "batch": cfg.batch_size, "k": k, "steps_per_s": r["median_rate"],
            "ms_per_step": 1e3 / r["median_rate"], "compile_s": r["compile_s"], "peak_mib": _peak_mib()}


def _repeat(fn, repeats: int) -> dict:
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times[1:])
    return {"median_s": med, "first_call_s": times[0], "compile_s": max(0.0, times[0] - med), "repeats": repeats,
            "times_s": times}, out


def mpc(work: Path, quick: bool) -> dict:
    import jax

    from contractlearn.evaluation import evaluate_trajectories, rollout
    from contractlearn.mpc import MPCConfig, MPCController
    from contractlearn.systems import Drone

    sys_ = Drone()
    model = _drone_model(work, quick)
    starts, steps = (32, 20) if quick else (256, 100)
    cfg = MPCConfig()
    ctrl = MPCController.for_system(sys_, model, cfg)
    x0s = sys_.sample_initial(jax.random.PRNGKey(0), starts)
    timing, traj = _repeat(lambda: rollout(sys_.step, ctrl, x0s, steps), 1 if not quick else 2)
    ev = evaluate_trajectories(traj, sys_.x_ref, sys_.position_indices, state_box=sys_.state_box)
    return {"system": "drone", "starts": starts, "steps": steps, **timing, "config": cfg.to_json(),
            "stabilized_fraction_at_these_steps": ev.stabilized_fraction, "peak_mib": _peak_mib()}


def rollout_stage(work: Path, quick: bool) -> dict:
    import jax

    from contractlearn.controllers import PolicyController
    from contractlearn.evaluation import rollout
    from contractlearn.policy import Policy
    from contractlearn.systems import Drone

    sys_ = Drone()
    ctrl = PolicyController(Policy(sys_, key=jax.random.PRNGKey(0)))
    starts, steps = 256, 100
    x0s = sys_.sample_initial(jax.random.PRNGKey(0), starts)
    timing, _ = _repeat(lambda: rollout(sys_.step, ctrl, x0s, steps), 5)
    return {"system": "drone", "starts": starts, "steps": steps, **timing,
            "start_steps_per_s": starts * steps / timing["median_s"], "peak_mib": _peak_mib()}


def policy_rate(work: Path, quick: bool) -> dict:
    return policy(work, quick, loss="rate")


def certify_stage(work: Path, quick: bool) -> dict:
    """Total time of the certificate of a briefly trained drone policy, at the CLI's --quick sizes or full."""
    from contractlearn.certify import CertifyConfig, certify_policy
    from contractlearn.contraction import PolicyConfig, train_policy
    from contractlearn.systems import Drone

    sys_ = Drone()
    ds = _drone_data(work, quick)
    model = _drone_model(work, quick)
    res = train_policy(sys_, model, ds.states, PolicyConfig(steps=100))
    train, val, _ = ds.split()
    cfg = CertifyConfig(coverage_samples=10000, state_samples=1024, data_points=1024, displacements=8) if quick \
        else CertifyConfig()
    t0 = time.perf_counter()
    certify_policy(sys_, model, res.policy, res.metric, train, val, cfg)
    return {"system": "drone", "config": cfg.to_json(), "total_s": time.perf_counter() - t0, "peak_mib": _peak_mib()}


def cql_stage(work: Path, quick: bool) -> dict:
    from contractlearn.offline_rl import CQLConfig, train_offline
    from contractlearn.systems import Drone

    ds = _drone_data(work, quick)
    cfg = CQLConfig(steps=300 if quick else 1500, log_every=100, checkpoint_every=10**9)
    clock = _Clock()
    train_offline(ds, Drone(), cfg, progress=clock)
    r = clock.rates()
    return {"system": "drone", "steps": cfg.steps, "batch": cfg.batch_size, "hidden": list(cfg.hidden),
            "steps_per_s": r["median_rate"], "first_interval_extra_s": r["compile_s"], "torch_threads": 1,
            "peak_mib": _peak_mib()}


STAGES = {"ilqr": ilqr, "dynamics": dynamics, "policy": policy, "policy_rate": policy_rate, "mpc": mpc,
          "rollout": rollout_stage, "certify": certify_stage, "cql": cql_stage}


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("stage", choices=list(STAGES))
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    out = STAGES[a.stage](a.work, a.quick)
    print(json.dumps(out, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
