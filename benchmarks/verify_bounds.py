"""How tight and how costly ``verify``'s bounds on rho are, recorded: ``python -m benchmarks.verify_bounds
--run STUDY/SYSTEM [--policy contraction_rate] [--dynamics learned true]``.

For each closed loop, with the first-order bound and with the smaller of it and the second-order
(Taylor) form: the bound on boxes centred at x_r (half-widths a fraction of X0's), and on 64 random
boxes in X0 of half-width 0.003 (the median of bound - rho(centre), and how many are verified at
rho <= 0.999); the compile time and the time per box of one batch of 64. Appends to
``benchmarks/verify_bounds.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from .__main__ import machine

ROOT = Path(__file__).resolve().parent
CENTRED = (1e-3, 3e-3, 1e-2, 3e-2)
BATCH = 64


def measure(run: Path, policy: str, dynamics: str, taylor: bool) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from contractlearn.study import RunFolder
    from contractlearn.verify.branch import bounder
    from contractlearn.verify.verify import closed_loop_of

    folder = RunFolder(run)
    system = folder.load_system()
    model = folder.load_dynamics(system)
    pol, met, _ = folder.load_policy(policy, system)
    scaled = lambda x: np.asarray(met.scaling.to_scaled(jnp.asarray(x, jnp.float64)))  # noqa: E731
    lo, hi, z_ref = scaled(system.initial_box.low), scaled(system.initial_box.high), scaled(system.x_ref)
    h = 0.5 * (hi - lo)
    loop, exact = closed_loop_of(system, model, pol, met, dynamics)
    step = bounder(loop, exact, taylor=taylor)
    c = np.tile(z_ref, (BATCH, 1))
    r = np.stack([h * s for s in CENTRED] + [h * CENTRED[0]] * (BATCH - len(CENTRED)))
    t0 = time.perf_counter()
    jax.block_until_ready(step(jnp.asarray(c), jnp.asarray(r)))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out, rho = jax.block_until_ready(step(jnp.asarray(c), jnp.asarray(r)))
    per_box = (time.perf_counter() - t0) / BATCH
    rng = np.random.default_rng(0)
    cr = lo + (hi - lo) * rng.uniform(size=(BATCH, len(lo)))
    out_r, rho_r = step(jnp.asarray(cr), jnp.asarray(np.tile(h * 3e-3, (BATCH, 1))))
    excess = np.asarray(out_r.bound) - np.asarray(rho_r)
    return {"policy": policy, "dynamics": dynamics, "bound": "taylor" if taylor else "first_order",
            "rho_ref": float(rho[0]), "centred": {str(s): float(b) for s, b in zip(CENTRED, out.bound)},
            "random_median_excess": float(np.median(excess)),
            "random_verified": int(np.sum(np.asarray(out_r.bound) <= 0.999)), "random_boxes": BATCH,
            "compile_s": compile_s, "per_box_s": per_box}


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, required=True, help="a system folder of `reproduce`")
    p.add_argument("--policy", default="contraction_rate")
    p.add_argument("--dynamics", nargs="+", default=["learned", "true"])
    a = p.parse_args()
    import contractlearn  # noqa: F401  (float64 on)

    rows = []
    for dyn in a.dynamics:
        for taylor in (False, True):
            rows.append(measure(a.run, a.policy, dyn, taylor))
            print(json.dumps(rows[-1]), flush=True)
    path = ROOT / "verify_bounds.json"
    history = json.loads(path.read_text()) if path.exists() else []
    entry = {"run": str(a.run), "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine(), "rows": rows}
    path.write_text(json.dumps(history + [entry], indent=2) + "\n")
