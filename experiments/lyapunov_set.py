"""How far a proven Lyapunov set S = {V <= 1} is from a verified one: rho sampled uniformly on S
(docs/certificate.md, "What the issue's form would take").

    python experiments/lyapunov_set.py --run STUDY/pendulum --policy m12 [--dynamics true] [--points 40000]

It reads the quadratic V that ``contractlearn verify`` stored in ``verification.json`` for the policy and
closed loop, samples S uniformly, and prints S's half-widths against X0's, the share of S inside X0, and
the share of S (inside X0, outside it) where the exact rate rho is below 1. Sampling only: a share below
100% shows that no proof can make S a verified set for this policy; a share of 100% proves nothing.
"""

from __future__ import annotations

import argparse
import json

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--run", required=True)
    p.add_argument("--policy", required=True)
    p.add_argument("--dynamics", choices=("learned", "true"), default="true")
    p.add_argument("--points", type=int, default=40000)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    import contractlearn  # noqa: F401  (float64 on)
    from contractlearn.study import RunFolder
    from contractlearn.verify.verify import closed_loop_of, scaled_region

    folder = RunFolder(a.run)
    system = folder.load_system()
    model = folder.load_dynamics(system)
    policy, metric, _ = folder.load_policy(a.policy, system)
    _, exact = closed_loop_of(system, model, policy, metric, a.dynamics)
    key = f"{a.policy}/{a.dynamics}"
    stored = json.loads(folder.verification.read_text()).get(key, {}).get("lyapunov")
    if not stored or not stored.get("P"):
        raise SystemExit(f"{folder.verification}: no fitted Lyapunov function under {key!r}; run verify first")
    P, centre = np.asarray(stored["P"]), np.asarray(stored["centre"])
    x0_lo, x0_hi = scaled_region(metric.scaling, system.initial_box)
    n = len(centre)
    rng = np.random.default_rng(a.seed)
    # uniform in the unit ball, then through P^(-1/2): uniform in the ellipsoid S
    u = rng.normal(size=(a.points, n))
    u *= (rng.uniform(size=(a.points, 1)) ** (1.0 / n)) / np.linalg.norm(u, axis=1, keepdims=True)
    z = centre + u @ np.linalg.cholesky(np.linalg.inv(P)).T
    rho = np.asarray(jax.jit(jax.vmap(exact))(jnp.asarray(z)))
    in_x0 = np.all((z >= x0_lo) & (z <= x0_hi), axis=1)
    ratio = np.sqrt(np.diag(np.linalg.inv(P))) / (0.5 * (x0_hi - x0_lo))
    print(f"{key}: S's half-widths over X0's, by state: " + ", ".join(
        f"{name} {r:.2f}" for name, r in zip(system.state_names, ratio)))
    print(f"share of S in X0: {in_x0.mean():.1%}")
    print(f"rho < 1 on S: {np.mean(rho < 1):.1%} (in X0: {np.mean(rho[in_x0] < 1):.1%}, outside X0: "
          f"{np.mean(rho[~in_x0] < 1):.1%}); largest sampled rho {np.max(rho):.3f}")
