"""Side-by-side ratios, the machine's matmul limit, and scaling (issue: performance).

    python -m benchmarks.ratios            # everything, into benchmarks/ratios.json
    python -m benchmarks.ratios --quick    # fewer repeats and sizes

Each measurement runs in its own process. "1 thread" runs are pinned to one core with ``taskset -c 0``
(XLA also told to use one thread; torch.set_num_threads(1)); "2 threads" runs use both cores. Every
number is the median of repeated calls after warm-up; compile time is excluded and reported apart.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
ONE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def _median_time(fn, repeats: int, warmup: int = 2) -> tuple[float, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return med, max(0.0, first - med)


# --- the pieces, each run inside a child process --------------------------------------------------
def _models(n=10, m=4, seed=0, drone=True):
    import jax

    import contractlearn  # noqa: F401
    from contractlearn.dynamics import LearnedDynamics
    from contractlearn.policy import ContractionMetric, Policy
    from contractlearn.systems import DataSystem, Drone

    if drone:
        system = Drone()
    else:
        system = DataSystem.from_card({"state_box": {"low": [-1.0] * n, "high": [1.0] * n},
                                       "control_box": {"low": [-1.0] * m, "high": [1.0] * m}, "x_ref": [0.0] * n})
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    dyn = LearnedDynamics(system.n, system.m, width=256, depth=3, angle_indices=system.angle_indices, key=k[0])
    # a small-gain model, so that long rollouts stay finite at every size
    dyn = jax.tree_util.tree_map(lambda a: a * 0.3 if hasattr(a, "ndim") and a.ndim == 2 else a, dyn)
    return system, dyn, Policy(system, key=k[1]), ContractionMetric(system, key=k[2])


def _batch(system, batch, n_starts, seed=1):
    import jax

    from contractlearn.contraction import sample_ball
    from contractlearn.dynamics import DTYPE

    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    x = system.state_box.sample(k[0], batch).astype(DTYPE)
    dz = sample_ball(k[1], (batch,), system.n, 0.1)
    x0s = system.initial_box.sample(k[2], n_starts).astype(DTYPE)
    return x, dz, x0s


def jax_train_step(batch=1024, n=10, k=40, n_starts=64, repeats=20, drone=True):
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optax

    from contractlearn.policy_training import PolicyConfig, _trainable, _with_trainable, policy_losses
    from contractlearn.dynamics import DTYPE
    from contractlearn.scaling import StateScaling

    system, dyn, pol, met = _models(n=n, m=max(1, n // 2) if not drone else 4, drone=drone)
    cfg = PolicyConfig(k=k, n_starts=n_starts, batch_size=batch)
    scaling = StateScaling.from_box(system.state_box)
    z_ref = scaling.to_scaled(jnp.asarray(system.x_ref, DTYPE))
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))
    trainable = _trainable(pol, met)
    opt_state = opt.init(eqx.filter(trainable, eqx.is_array))
    x, dz, x0s = _batch(system, batch, n_starts)

    params, static = eqx.partition(trainable, eqx.is_array)

    def pure(params, opt_state, x, dz, x0s):
        def loss_of(p):
            return policy_losses(_with_trainable(pol, met, eqx.combine(p, static)), dyn, scaling, z_ref, x, x0s, dz, cfg)[0]
        loss, grads = jax.value_and_grad(loss_of)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    step = jax.jit(pure)
    inner = 10  # as in train_policy, steps run inside one lax.scan: no dispatch between them

    @jax.jit
    def steps(params, opt_state):
        def body(carry, _):
            p, o, loss = pure(*carry, x, dz, x0s)
            return (p, o), loss
        return jax.lax.scan(body, (params, opt_state), None, length=inner)

    def once():
        jax.block_until_ready(steps(params, opt_state))

    med, compile_s = _median_time(once, max(3, repeats // 2))
    out = {"median_s": med / inner, "compile_s": compile_s, "steps_per_call": inner}
    cost = step.lower(params, opt_state, x, dz, x0s).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    out["xla_flops"] = float(cost.get("flops", float("nan")))
    out["xla_bytes_accessed"] = float(cost.get("bytes accessed", float("nan")))
    # the loss at the initial weights, for the check against torch
    out["loss"] = float(step(params, opt_state, x, dz, x0s)[2])
    return out


def jax_train_parts(batch=1024, k=40, n_starts=64, repeats=10):
    """Forward and backward of each half of the loss alone: where the step's time goes."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from contractlearn.contraction import _norm, closed_loop, contraction_terms, tracking_rollout
    from contractlearn.policy_training import _trainable, _with_trainable
    from contractlearn.dynamics import DTYPE
    from contractlearn.scaling import StateScaling

    system, dyn, pol, met = _models()
    scaling = StateScaling.from_box(system.state_box)
    z_ref = scaling.to_scaled(jnp.asarray(system.x_ref, DTYPE))
    x, dz, x0s = _batch(system, batch, n_starts)
    params, static = eqx.partition(_trainable(pol, met), eqx.is_array)

    def l_u(p):
        po, me = _with_trainable(pol, met, eqx.combine(p, static))
        after, before = jax.vmap(lambda a, d: contraction_terms(me, closed_loop(dyn, po), scaling, a, d))(x, dz)
        return jnp.mean(after - before)

    def l_tr(p):
        po, _ = _with_trainable(pol, met, eqx.combine(p, static))
        final = jax.vmap(lambda a: tracking_rollout(dyn, po, a, k)[-1])(x0s)
        return jnp.mean(_norm(scaling.to_scaled(final) - z_ref))

    out = {}
    for name, f in (("L_u_1024", l_u), (f"L_tr_{n_starts}x{k}", l_tr)):
        g = jax.jit(jax.value_and_grad(f))
        out[name] = _median_time(lambda: jax.block_until_ready(g(params)), repeats)[0]
    return out


def torch_train_parts(batch=1024, k=40, n_starts=64, repeats=10, threads=1):
    import numpy as np
    import torch

    from .torch_reference import Reference

    torch.set_num_threads(threads)
    system, dyn, pol, met = _models()
    ref = Reference(pol, met, dyn)
    x, dz, x0s = (torch.tensor(np.asarray(a)) for a in _batch(system, batch, n_starts))
    z_ref = (torch.tensor(np.asarray(system.x_ref), dtype=torch.float32) - ref.x_c) / ref.x_h
    norm = lambda v: torch.sqrt((v * v).sum(-1) + 1e-20)  # noqa: E731

    def l_u():
        x_next = ref.g(x)
        dz_next = (ref.g(x + dz * ref.x_h) - x_next) / ref.x_h
        after = norm((ref.metric(x_next) @ dz_next[..., None])[..., 0])
        before = norm((ref.metric(x) @ dz[..., None])[..., 0])
        (after - before).mean().backward()

    def l_tr():
        y = x0s
        for _ in range(k):
            y = ref.g(y)
        norm((y - ref.x_c) / ref.x_h - z_ref).mean().backward()

    return {"L_u_1024": _median_time(l_u, repeats)[0], f"L_tr_{n_starts}x{k}": _median_time(l_tr, repeats)[0]}


def torch_train_step(batch=1024, k=40, n_starts=64, repeats=20, threads=1):
    import numpy as np
    import torch

    from .torch_reference import Reference, make_train_step

    torch.set_num_threads(threads)
    system, dyn, pol, met = _models()
    ref = Reference(pol, met, dyn)
    x, dz, x0s = (torch.tensor(np.asarray(a)) for a in _batch(system, batch, n_starts))
    z_ref = (torch.tensor(np.asarray(system.x_ref), dtype=torch.float32) - ref.x_c) / ref.x_h
    with torch.no_grad():
        loss0 = float(ref.loss(x, dz, x0s, k, z_ref))
    step = make_train_step(ref)
    med, compile_s = _median_time(lambda: step(x, dz, x0s, k, z_ref), repeats)
    return {"median_s": med, "first_call_extra_s": compile_s, "loss": loss0}


def jax_rollout(batch=256, horizon=100, repeats=10, n=10, drone=True):
    import jax
    import jax.numpy as jnp

    from contractlearn.controllers import PolicyController
    from contractlearn.evaluation import rollout

    system, dyn, pol, _ = _models(n=n, m=max(1, n // 2) if not drone else 4, drone=drone)
    x0s = system.initial_box.sample(jax.random.PRNGKey(3), batch)
    step = system.step if drone else dyn
    if not drone:
        x0s = x0s.astype(jnp.float32)
    holder = {}

    def once():
        holder["t"] = rollout(step, PolicyController(pol, "float32"), x0s, horizon)  # as the torch reference

    med, compile_s = _median_time(once, repeats)
    return {"median_s": med, "compile_s": compile_s, "final_state_sum": float(holder["t"].states[:, -1].sum()),
            "policy_precision": "float32"}


def torch_rollout(batch=256, horizon=100, repeats=10, threads=1):
    import jax
    import numpy as np
    import torch

    from .torch_reference import Reference, rollout

    torch.set_num_threads(threads)
    system, dyn, pol, met = _models()
    ref = Reference(pol, met, dyn)
    x0s = torch.tensor(np.asarray(system.initial_box.sample(jax.random.PRNGKey(3), batch)), dtype=torch.float64)
    holder = {}
    med, first = _median_time(lambda: holder.__setitem__("t", rollout(ref, x0s, horizon)), repeats)
    return {"median_s": med, "first_call_extra_s": first, "final_state_sum": float(holder["t"][:, -1].sum())}


def mpc_batch_vs_loop(batch=256, repeats=5):
    import jax
    import jax.numpy as jnp

    from contractlearn.mpc import MPCConfig, MPCController

    system, dyn, _, _ = _models()
    ctrl = MPCController.for_system(system, dyn, MPCConfig())
    xs = system.initial_box.sample(jax.random.PRNGKey(4), batch)
    act = jax.jit(lambda st, x: ctrl.act(st, x))
    st_b = ctrl.reset(xs)
    st_1 = ctrl.reset(xs[:1])

    def batched():
        jax.block_until_ready(act(st_b, xs))

    def loop():
        for i in range(batch):
            jax.block_until_ready(act(st_1, xs[i:i + 1]))

    b_med, b_compile = _median_time(batched, repeats)
    l_med, l_compile = _median_time(loop, max(1, repeats // 2), warmup=1)
    u_b = act(st_b, xs)[0]
    u_l = jnp.concatenate([act(st_1, xs[i:i + 1])[0] for i in range(batch)])
    return {"batched_s": b_med, "loop_s": l_med, "batched_compile_s": b_compile,
            "max_input_difference": float(jnp.max(jnp.abs(u_b - u_l)))}


def matmul_peak(size=2048, repeats=10):
    import jax
    import jax.numpy as jnp
    import numpy as np

    a = jnp.asarray(np.random.default_rng(0).normal(size=(size, size)), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    med, _ = _median_time(lambda: f(a).block_until_ready(), repeats)
    an = np.asarray(a)
    med_np, _ = _median_time(lambda: an @ an, repeats)
    flops = 2.0 * size**3
    return {"size": size, "jax_flops_per_s": flops / med, "numpy_flops_per_s": flops / med_np}


PIECES = {f.__name__: f for f in (jax_train_step, jax_train_parts, torch_train_parts, torch_train_step, jax_rollout, torch_rollout, mpc_batch_vs_loop,
                                  matmul_peak)}


def _child(name: str, threads: int, kwargs: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT.parent) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "benchmarks.ratios", "--piece", name, "--kwargs", json.dumps(kwargs)]
    if threads == 1:
        env["XLA_FLAGS"] = ONE_THREAD_XLA
        cmd = ["taskset", "-c", "0", *cmd]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT.parent, timeout=1800)
    if result.returncode != 0:
        return {"error": result.stderr[-2000:]}
    return json.loads(result.stdout.strip().splitlines()[-1])


def _slope(xs, ys) -> float:
    import numpy as np

    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def main(quick: bool, parts=("ratios", "mpc", "scaling"), previous: dict | None = None) -> dict:
    rep = 5 if quick else 20
    out: dict = dict(previous or {})
    out["command"] = "python -m benchmarks.ratios" + (" --quick" if quick else "")
    for threads in ((1, 2) if "ratios" in parts else ()):
        t = {}
        t["jax_train_step"] = _child("jax_train_step", threads, {"repeats": rep})
        t["torch_train_step"] = _child("torch_train_step", threads, {"repeats": rep, "threads": threads})
        t["jax_rollout"] = _child("jax_rollout", threads, {"repeats": max(3, rep // 2)})
        t["torch_rollout"] = _child("torch_rollout", threads, {"repeats": max(3, rep // 2), "threads": threads})
        t["matmul"] = _child("matmul_peak", threads, {})
        t["jax_parts"] = _child("jax_train_parts", threads, {"repeats": max(3, rep // 2)})
        t["torch_parts"] = _child("torch_train_parts", threads, {"repeats": max(3, rep // 2), "threads": threads})
        for what in ("train_step", "rollout"):
            j, p = t[f"jax_{what}"], t[f"torch_{what}"]
            if "median_s" in j and "median_s" in p:
                t[f"{what}_ratio_jax_over_torch"] = j["median_s"] / p["median_s"]
        j = t["jax_train_step"]
        if "xla_flops" in j and "jax_flops_per_s" in t["matmul"]:
            j["achieved_flops_per_s"] = j["xla_flops"] / j["median_s"]
            j["percent_of_matmul_peak"] = 100.0 * j["achieved_flops_per_s"] / t["matmul"]["jax_flops_per_s"]
        out[f"threads_{threads}"] = t
        print(json.dumps({threads: {k: v for k, v in t.items() if "ratio" in k}}), flush=True)
    if "mpc" in parts:
        out["mpc"] = _child("mpc_batch_vs_loop", 2, {"batch": 64 if quick else 256})
    if "batched_s" in out.get("mpc", {}):
        out["mpc"]["ratio_batched_over_loop"] = out["mpc"]["batched_s"] / out["mpc"]["loop_s"]
    scaling = {}
    grids = {"batch": [256, 1024, 4096, 8192], "n": [4, 10, 20, 40], "k": [10, 40, 100]}
    if quick:
        grids = {"batch": [256, 1024], "n": [4, 10], "k": [10, 40]}
    for axis, values in (grids.items() if "scaling" in parts else ()):
        rows = []
        for v in values:
            kw = {"repeats": 3 if quick else 5, "drone": False, "n": 10}
            if axis == "batch":
                kw["batch"] = v
            elif axis == "n":
                kw["n"] = v
            else:
                kw["k"] = v
            train = _child("jax_train_step", 2, kw)
            roll_kw = {"repeats": 3, "drone": False, "n": kw["n"], "batch": kw.get("batch", 256),
                       "horizon": 100 if axis != "k" else 10 * v // 4}
            roll = _child("jax_rollout", 2, roll_kw)
            rows.append({axis: v, "train_step_s": train.get("median_s"), "rollout_s": roll.get("median_s")})
        xs = [r[axis] for r in rows]
        scaling[axis] = {"rows": rows,
                         "train_step_exponent": _slope(xs, [r["train_step_s"] for r in rows]),
                         "rollout_exponent": _slope(xs, [r["rollout_s"] for r in rows])}
    if scaling:
        out["scaling"] = {**out.get("scaling", {}), **scaling}
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--piece")
    parser.add_argument("--kwargs", default="{}")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(ROOT / "ratios.json"))
    parser.add_argument("--parts", nargs="+", default=["ratios", "mpc", "scaling"],
                        help="ratios, mpc, scaling; the others are kept from an existing --out file")
    args = parser.parse_args()
    if args.piece:
        print(json.dumps(PIECES[args.piece](**json.loads(args.kwargs))))
    else:
        previous = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else None
        result = main(args.quick, tuple(args.parts), previous)
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")
