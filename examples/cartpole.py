"""Tutorial: bring your own robot. A cart-pole, from its equations to a certificate.

The system is defined in the 30 lines between the two rulers below; everything after them is the
pipeline: offline iLQR data, the learned dynamics f'(x,u), a contraction policy (the rate
variant), closed-loop evaluation on the true dynamics, and the certificate.

    python examples/cartpole.py            # a small run, a few minutes on a laptop CPU
    python examples/cartpole.py --smoke    # seconds; the numbers mean nothing (the test suite runs this)

The same system works from the command line by its file path, for example
    contractlearn reproduce --system examples/cartpole.py:cartpole --quick --out study_cartpole
"""

import sys

import jax.numpy as jnp
import numpy as np

from contractlearn.systems import define_system


# ---- the system: 30 lines -------------------------------------------------------------------------
def cartpole_dynamics(x, u, m_cart=1.0, m_pole=0.1, length=0.5, g=9.81):
    """x = [p, theta, v, omega] (theta = 0 upright), u = [force]; the classic frictionless cart-pole."""
    _, theta, v, omega = x
    s, c = jnp.sin(theta), jnp.cos(theta)
    total = m_cart + m_pole
    tmp = (u[0] + m_pole * length * omega**2 * s) / total
    alpha = (g * s - c * tmp) / (length * (4.0 / 3.0 - m_pole * c**2 / total))
    a = tmp - m_pole * length * alpha * c / total
    return jnp.stack([v, omega, a, alpha])


def cartpole():
    return define_system(
        "cartpole",
        cartpole_dynamics,
        state_box=([-3.0, -0.8, -3.0, -4.0], [3.0, 0.8, 3.0, 4.0]),
        control_box=([-10.0], [10.0]),
        initial_box=([-1.0, -0.2, -0.5, -0.5], [1.0, 0.2, 0.5, 0.5]),
        x_ref=[0.0, 0.0, 0.0, 0.0],
        u_ref=[0.0],
        dt=0.1,
        horizon=50,
        state_names=("p", "theta", "v", "omega"),
        control_names=("force",),
        angle_indices=(1,),
        position_indices=(0,),
        # the upright pole falls under u = 0, so iLQR is seeded by a crude PD push under the pole
        warm_start=lambda x: jnp.stack([x[0] + 30.0 * x[1] + 2.0 * x[2] + 5.0 * x[3]]),
    )
# ---------------------------------------------------------------------------------------------------


def main(smoke: bool = False) -> dict:
    from contractlearn import (DynamicsConfig, PolicyConfig, PolicyController, RateLoss, data_view, evaluate,
                               fit_dynamics, train_policy)
    from contractlearn.certify import CertifyConfig, certify_policy
    from contractlearn.data.generate import ILQRDataConfig, generate_dataset

    system = cartpole()
    size = dict(episodes=8, dyn=150, pol=30, starts=16) if smoke else dict(episodes=60, dyn=1500, pol=800, starts=256)

    data = generate_dataset(system, ILQRDataConfig(episodes=size["episodes"], seed=0))
    print(f"data: {data.num_episodes} episodes, {data.info['reached_fraction']:.0%} reached x_r")

    model, fit = fit_dynamics(data, angle_indices=system.angle_indices, config=DynamicsConfig(steps=size["dyn"]))
    print(f"dynamics: one-step test MSE {fit.test_mse:.3g}")

    # the policy sees the data view: the card, and u_r estimated from the model (not the true u_r)
    view, u_r = data_view(system, model)
    print(f"u_r from the model: {np.round(u_r.u_ref, 4)} (true {np.round(u_r.u_ref_true, 4)})")
    trained = train_policy(view, model, data.states, PolicyConfig(objective=RateLoss(), steps=size["pol"]))
    evaluation, _ = evaluate(system, PolicyController(trained.policy), n_starts=size["starts"], seed=1)
    summary = evaluation.summary()
    print(f"policy on the true cart-pole: RMSE {summary['rmse_mean']:.3f}, "
          f"stabilised {summary['stabilized_fraction']:.0%} of {summary['n_starts']} starts")

    train, held_out, _ = data.split(seed=DynamicsConfig().split_seed)
    small = CertifyConfig(coverage_samples=2000, state_samples=256, data_points=256, displacements=4, refine_top=4,
                          refine_steps=5) if smoke else CertifyConfig()
    cert = certify_policy(system, model, trained.policy, trained.metric, train, held_out, small)
    for key, verdict in cert.verdict.items():
        print(f"{key}: {verdict}")
    return {"summary": summary, "certificate": cert.to_json()}


if __name__ == "__main__":
    main(smoke="--smoke" in sys.argv)
