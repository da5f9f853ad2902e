"""The region of attraction (verify/attraction.py) of a verified policy, with the ball of guaranteed starts
that ``contractlearn verify`` stored for it, and what limits it (docs/certificate.md, "A region of
attraction by backward reachability").

    python experiments/attraction.py --run STUDY/pendulum --policy m12 [--dynamics true] [--steps 4]
        [--budget-s 300] [--probe]

``--probe`` first prints, from sampled trajectories of the closed loop, how many steps X0's starts take to
enter the ball and how fast the metric distance shrinks, and then how tight the K-step orbit bound is on
cells of several sizes at several distances from the fixed point.
"""

from __future__ import annotations

import argparse
import json
import time

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--run", required=True)
    p.add_argument("--policy", required=True)
    p.add_argument("--dynamics", choices=("learned", "true"), default="true")
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--budget-s", type=float, default=300.0)
    p.add_argument("--probe", action="store_true")
    a = p.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    import contractlearn  # noqa: F401
    from contractlearn.console import console
    from contractlearn.policy import cast_floats
    from contractlearn.study import RunFolder
    from contractlearn.verify.attraction import attraction_set, orbit_bounds, orbit_hull
    from contractlearn.verify.basin import Basin, estimate_fixed_point, max_norm_over_boxes
    from contractlearn.verify.verify import closed_loop_of, scaled_region

    folder = RunFolder(a.run)
    system = folder.load_system()
    model = folder.load_dynamics(system)
    pol, met, _ = folder.load_policy(a.policy, system)
    stored = json.loads(folder.verification.read_text()).get(f"{a.policy}/{a.dynamics}")
    if not stored or not stored.get("guaranteed_starts"):
        raise SystemExit(f"{folder.verification} has no ball of guaranteed starts for {a.policy}/{a.dynamics}: "
                         f"run `contractlearn verify --run {a.run} --policy {a.policy} --dynamics {a.dynamics}` first")
    basin = Basin(**stored["guaranteed_starts"])
    loop, _ = closed_loop_of(system, model, pol, met, a.dynamics)
    loop64, _ = closed_loop_of(system, *(cast_floats(m, jnp.float64) for m in (model, pol, met)), a.dynamics)
    z_ref = np.asarray(met.scaling.to_scaled(jnp.asarray(system.x_ref, jnp.float64)), np.float64)
    x0_lo, x0_hi = scaled_region(met.scaling, system.initial_box)
    lt = estimate_fixed_point(loop, z_ref, iterate=loop64.g).lt
    centre = np.asarray(basin.centre)
    console.print(f"ball of guaranteed starts: E-radius {basin.radius:.4g}, rate {basin.rate:.4f}")
    orbit = orbit_bounds(loop, a.steps)

    if a.probe:
        z0 = jax.random.uniform(jax.random.PRNGKey(0), (1024, system.n), jnp.float64, x0_lo, x0_hi)
        run = jax.jit(jax.vmap(lambda z: jax.lax.scan(lambda x, _: (loop64.g(x), x), z, None,
                                                      length=int(system.horizon))[1]))
        d = np.linalg.norm((np.asarray(run(z0)) - centre) @ lt.T, axis=-1)
        inside = d <= basin.radius
        enter = np.where(inside.any(axis=1), np.argmax(inside, axis=1), -1)
        shrink = (d[:, 1:] / d[:, :-1])[d[:, :-1] > basin.radius]
        console.print(f"sampled: steps to enter the ball median {np.median(enter[enter >= 0]):.0f}, max "
                      f"{enter.max()}, never {np.mean(enter < 0):.1%}; E-distance shrinks per step by median "
                      f"{np.median(shrink):.3f}, at most {shrink.max():.3f}")
        dirs = np.random.default_rng(0).normal(size=(16, system.n))
        dirs /= np.linalg.norm(dirs @ lt.T, axis=1)[:, None]
        for dist in (0.04, 0.08, 0.16):
            for half in (0.002, 0.005, 0.01, 0.02):
                lo, hi = jax.device_get(orbit(jnp.asarray(centre + dist * dirs), jnp.full((16, system.n), half)))
                far = [np.median(max_norm_over_boxes(lt, 0.5 * (lo[:, k] + hi[:, k]) - centre,
                                                     0.5 * (hi[:, k] - lo[:, k]))) for k in range(a.steps)]
                console.print(f"cells of half-width {half} at E-distance {dist}: farthest E-distance after k = 1.."
                              f"{a.steps} steps (median of 16) " + " ".join(f"{v:.3g}" for v in far))

    r_lo, r_hi = orbit_hull(loop64.g, x0_lo, x0_hi, int(system.horizon))
    t0 = time.perf_counter()
    res = attraction_set(orbit, basin, lt, r_lo, r_hi, x0_lo, x0_hi, batch=64, budget_s=a.budget_s,
                         progress=lambda d: console.print(d))
    console.print(res)
    console.print(f"{time.perf_counter() - t0:.0f} s (compilation included)")
