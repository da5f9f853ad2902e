"""How tight and how costly ``verify``'s bounds on rho are, recorded: ``python -m benchmarks.verify_bounds
--run STUDY/SYSTEM [--policy contraction_rate] [--dynamics learned true]``.

For each closed loop and each form of the bound (``--forms``: ``first_order``, the mean-value form;
``taylor``, the smaller of it and the second-order form; ``taylor_model``, what ``verify`` uses): the
bound on boxes centred at x_r (half-widths a fraction of X0's), and on 64 random boxes in X0 of
half-width ``--width`` (0.003; the median of bound - rho(centre), and how many are verified at
rho <= 0.999); the compile time, and the time per box over the random boxes, in the batches
``verify`` uses (:func:`contractlearn.verify.verify.default_batch`). Appends to
``benchmarks/verify_bounds.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from .__main__ import machine

ROOT = Path(__file__).resolve().parent
CENTRED = (1e-3, 3e-3, 1e-2, 3e-2, 5e-2, 1e-1)
FORMS = ("first_order", "taylor", "taylor_model")
BOXES = 64


def measure(run: Path, policy: str, dynamics: str, form: str, width: float = 3e-3, centred=CENTRED) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from contractlearn.study import RunFolder
    from contractlearn.verify.branch import bounder
    from contractlearn.verify.verify import closed_loop_of, default_batch

    folder = RunFolder(run)
    system = folder.load_system()
    model = folder.load_dynamics(system)
    pol, met, _ = folder.load_policy(policy, system)
    scaled = lambda x: np.asarray(met.scaling.to_scaled(jnp.asarray(x, jnp.float64)))  # noqa: E731
    lo, hi, z_ref = scaled(system.initial_box.low), scaled(system.initial_box.high), scaled(system.x_ref)
    h = 0.5 * (hi - lo)
    loop, exact = closed_loop_of(system, model, pol, met, dynamics)
    taylor, taylor_model = form == "taylor", form == "taylor_model"
    step = bounder(loop, exact, taylor=taylor, taylor_model=taylor_model)
    batch = default_batch(system.n, taylor, taylor_model)

    def bound_all(c, r):  # in calls of the batch verify uses, padded with the first box
        bounds, rhos = [], []
        for s in range(0, len(c), batch):
            cc, rr = c[s:s + batch], r[s:s + batch]
            pad = batch - len(cc)
            out, rho = step(jnp.asarray(np.concatenate([cc, np.repeat(cc[:1], pad, 0)])),
                            jnp.asarray(np.concatenate([rr, np.repeat(rr[:1], pad, 0)])))
            bounds.append(np.asarray(out.bound)[:len(cc)])
            rhos.append(np.asarray(rho)[:len(cc)])
        return np.concatenate(bounds), np.concatenate(rhos)

    c = np.tile(z_ref, (len(centred), 1))
    r = np.stack([h * s for s in centred])
    t0 = time.perf_counter()
    jax.block_until_ready(step(jnp.asarray(np.repeat(c[:1], batch, 0)), jnp.asarray(np.repeat(r[:1], batch, 0))))
    compile_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    cr = lo + (hi - lo) * rng.uniform(size=(BOXES, len(lo)))
    t0 = time.perf_counter()
    cr = np.clip(cr, lo + h * width, hi - h * width)
    bound_r, rho_r = bound_all(cr, np.tile(h * width, (BOXES, 1)))
    per_box = (time.perf_counter() - t0) / BOXES
    bound_c, rho_c = bound_all(c, r)
    excess = bound_r - rho_r
    return {"policy": policy, "dynamics": dynamics, "bound": form, "random_width": width,
            "rho_ref": float(rho_c[0]), "centred": {str(s): float(b) for s, b in zip(centred, bound_c)},
            "random_median_excess": float(np.median(excess)),
            "random_verified": int(np.sum(bound_r <= 0.999)), "random_boxes": BOXES, "batch": batch,
            "compile_s": compile_s, "per_box_s": per_box}


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, required=True, help="a system folder of `reproduce`")
    p.add_argument("--policy", default="contraction_rate")
    p.add_argument("--dynamics", nargs="+", default=["learned", "true"])
    p.add_argument("--forms", nargs="+", default=list(FORMS), choices=FORMS)
    p.add_argument("--width", type=float, default=3e-3, help="the random boxes' half-width, a fraction of X0's")
    p.add_argument("--centred", type=float, nargs="+", default=list(CENTRED),
                   help="the centred boxes' half-widths, fractions of X0's")
    a = p.parse_args()
    import contractlearn  # noqa: F401  (float64 on)

    rows = []
    for dyn in a.dynamics:
        for form in a.forms:
            rows.append(measure(a.run, a.policy, dyn, form, a.width, tuple(a.centred)))
            print(json.dumps(rows[-1]), flush=True)
    path = ROOT / "verify_bounds.json"
    history = json.loads(path.read_text()) if path.exists() else []
    entry = {"run": str(a.run), "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine(), "rows": rows}
    path.write_text(json.dumps(history + [entry], indent=2) + "\n")
