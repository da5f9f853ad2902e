"""Where one drone policy-training step's time goes, per loss: the k-step tracking rollouts, the
contraction terms (two closed-loop model calls per data point), the Jacobians and the LAPACK calls
of the exact rate, the optimiser, and the rest.

    python -m benchmarks.step_profile [--run STUDY/drone] [--losses paper,rate,no_contraction]   # benchmarks/step_profile.json

Each part is the forward and backward pass of that term alone (its ``value_and_grad`` with respect to
both networks, jitted by itself), timed as the median of repeated calls after a warm-up; "the rest" is
the whole step less the parts. XLA's cost analysis gives each part's floating-point operations, and
with the machine's matmul limit (``benchmarks.ratios``) its share of that limit: a part far below it
with few operations per call is bound by latency (the sequence of small kernels), one near it by
arithmetic. The step is timed as the study runs it: ``steps`` of it in one ``lax.scan``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from .flops import flops

ROOT = Path(__file__).resolve().parent


def _median_s(fn, args, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn(*args))  # compile and warm
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_rate(rows: int, width: int = 256, length: int = 200) -> float:
    """FLOP/s of a chain of ``length`` (rows x width) @ (width x width) float32 matmuls in one scan: what
    matmuls of a part's shape reach here (the rollout's are 64 rows, the contraction terms' 1024)."""
    import jax
    import jax.numpy as jnp

    w = jnp.full((width, width), 1.0 / width, jnp.float32)
    chain = jax.jit(lambda x: jax.lax.scan(lambda c, _: (c @ w, None), x, None, length=length)[0])
    return 2.0 * rows * width * width * length / _median_s(chain, (jnp.ones((rows, width), jnp.float32),), 10)


def profile(system, model, states, config, repeats: int, chunk_steps: int) -> dict:
    """The parts of one step of ``config`` (resolved) on ``model``, in milliseconds and FLOPs."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from contractlearn.angles import angles_of
    from contractlearn.contraction import closed_loop, contraction_terms, rate_from_parts, sample_ball, tracking_rollout
    from contractlearn.dynamics import DTYPE
    from contractlearn.policy_training import (_chunk_function, _initial_state, _optimiser, _step_function,
                                               _trainable, _with_trainable)
    from contractlearn.scaling import StateScaling, scaled_error

    config = config.resolved(system.dt)
    objective = config.objective
    opt = _optimiser(config)
    state, kloop = _initial_state(system, config, opt)
    scaling = StateScaling.from_box(system.state_box)
    z_ref = scaling.to_scaled(jnp.asarray(system.x_ref, DTYPE))
    angles = angles_of(model)
    rng = np.random.default_rng(0)
    batch = min(config.batch_size, len(states))
    x_data = jnp.asarray(states[rng.integers(0, len(states), batch)], DTYPE)
    dz = sample_ball(jax.random.PRNGKey(1), (batch,), system.n, config.lambda_)
    x0s = jnp.asarray(rng.uniform(system.initial_box.low, system.initial_box.high, (config.n_starts, system.n)), DTYPE)
    trainable = eqx.filter(_trainable(state.policy, state.metric), eqx.is_array)
    static = eqx.filter(_trainable(state.policy, state.metric), eqx.is_array, inverse=True)

    def networks(tr):
        return _with_trainable(state.policy, state.metric, eqx.combine(tr, static))

    def tracking(tr):
        policy, _ = networks(tr)
        traj = jax.vmap(lambda x: tracking_rollout(model, policy, x, config.k))(x0s)
        return jnp.mean(scaled_error(scaling, traj[:, -1] if config.tracking == "final" else traj, z_ref, angles))

    def terms(tr):
        policy, metric = networks(tr)
        g = closed_loop(model, policy)
        after, before = jax.vmap(lambda x, d: contraction_terms(metric, g, scaling, x, d, angles))(x_data, dz)
        return jnp.mean(after - before)

    points = x_data[: getattr(objective, "points", 256)]
    chunk = getattr(objective, "chunk", 128)

    def jacobian_at(tr, x):  # the closed loop's Jacobian in scaled coordinates, through policy and model
        g = closed_loop(model, networks(tr)[0])
        return jax.jacfwd(lambda z: scaling.to_scaled(g(scaling.from_scaled(z))))(scaling.to_scaled(x))

    def jacobians(tr):
        return jnp.sum(jax.lax.map(lambda x: jacobian_at(tr, x), points, batch_size=chunk) ** 2)

    fixed_jacobians = jax.jit(lambda tr: jax.lax.map(lambda x: jacobian_at(tr, x), points, batch_size=chunk))

    def lapack(tr, jac):  # the rate from given Jacobians: the metric at x and g(x), Cholesky, solve, eigvalsh
        policy, metric = networks(tr)
        g = closed_loop(model, policy)
        rho = jax.lax.map(lambda a: rate_from_parts(metric(a[0]), metric(g(a[0])), a[1]), (points, jac),
                          batch_size=chunk)
        return jnp.mean(rho**2)

    parts = {"tracking rollouts": (tracking, (trainable,))}
    if objective.uses_metric:
        parts["contraction terms (two model calls per point)"] = (terms, (trainable,))
    if objective.kind == "rate":
        parts["exact rate: Jacobians (jacfwd through the model)"] = (jacobians, (trainable,))
        parts["exact rate: metric and LAPACK (Cholesky, solve, eigvalsh)"] = (lapack, (trainable,
                                                                                      fixed_jacobians(trainable)))
    out: dict = {"loss": objective.kind, "k": config.k, "batch": batch, "n_starts": config.n_starts,
                 "parts": {}}
    for name, (fn, args) in parts.items():
        grad = jax.value_and_grad(fn)  # with respect to the networks only
        out["parts"][name] = {"ms": 1e3 * _median_s(jax.jit(grad), args, repeats), "flops": flops(grad, *args)}
    grads = jax.grad(tracking)(trainable)
    opt_state = state.opt_state
    update = lambda g, s, p: eqx.apply_updates(p, opt.update(g, s, p)[0])  # noqa: E731
    out["parts"]["optimiser"] = {"ms": 1e3 * _median_s(jax.jit(update), (grads, opt_state, trainable), repeats),
                                 "flops": flops(update, grads, opt_state, trainable)}

    step = _step_function(system, config, opt, batch)
    run_chunk = _chunk_function(step)
    data = jnp.asarray(states, DTYPE)
    args = (model, data, len(states), kloop)
    # a chunk of the study's own step in one lax.scan, as train_policy runs it
    jax.block_until_ready(run_chunk(state, chunk_steps, args))
    times = []
    for _ in range(max(3, repeats // 10)):
        t0 = time.perf_counter()
        jax.block_until_ready(run_chunk(state, chunk_steps, args))
        times.append((time.perf_counter() - t0) / chunk_steps)
    out["step_ms"] = 1e3 * statistics.median(times)
    out["step_flops"] = flops(step, state, *args)
    out["parts"]["the rest"] = {"ms": out["step_ms"] - sum(p["ms"] for p in out["parts"].values()), "flops": None}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.step_profile", description=__doc__.split("\n\n")[0])
    p.add_argument("--losses", default="paper,rate,no_contraction")
    p.add_argument("--run", type=Path, default=None, help="a drone study's system folder (STUDY/drone): its data "
                                                         "and model 0 instead of the benchmark's own")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--chunk-steps", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="a check that it runs: few repeats, one loss")
    p.add_argument("--work", type=Path, default=ROOT / ".work")
    p.add_argument("--out", type=Path, default=ROOT / "step_profile.json")
    a = p.parse_args(argv)

    from contractlearn.contraction import NoContraction, PolicyConfig
    from contractlearn.methods import LOSSES
    from contractlearn.systems import Drone

    from . import ratios
    from .__main__ import machine
    from .stages import _drone_data, _drone_model

    system = Drone()
    if a.run is not None:
        from contractlearn.study import RunFolder

        folder = RunFolder(a.run)
        ds, model = folder.load_dataset(system), folder.load_dynamics(system)
    else:
        a.work.mkdir(parents=True, exist_ok=True)
        ds, model = _drone_data(a.work, a.quick), _drone_model(a.work, a.quick)
    losses = a.losses.split(",")[:1] if a.quick else a.losses.split(",")
    repeats = 3 if a.quick else a.repeats
    peak = ratios.matmul_peak()["jax_flops_per_s"]
    result = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
              "command": "python -m benchmarks.step_profile " + " ".join(argv or []),
              "matmul_peak_flops_per_s": peak,
              "matmul_chain_flops_per_s_by_rows": {rows: matmul_rate(rows) for rows in (64, 320, 1024)}, "losses": {}}
    for loss in losses:
        objective = NoContraction() if loss == "no_contraction" else LOSSES[loss].objective
        r = profile(system, model, ds.states, PolicyConfig(objective=objective), repeats, 3 if a.quick else a.chunk_steps)
        for part in r["parts"].values():
            if part["flops"]:
                part["percent_of_matmul_peak"] = 100.0 * part["flops"] / (part["ms"] / 1e3) / peak
        r["step_percent_of_matmul_peak"] = 100.0 * r["step_flops"] / (r["step_ms"] / 1e3) / peak
        result["losses"][loss] = r
        print(json.dumps({loss: {"step_ms": round(r["step_ms"], 2),
                                 **{k: round(v["ms"], 2) for k, v in r["parts"].items()}}}), flush=True)
    from contractlearn._io import write_json

    write_json(a.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
