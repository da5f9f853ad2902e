import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contractlearn  # noqa: F401  (float64)
from contractlearn.systems import Box, Car, DoublePendulum, Drone, rk4_step


def test_rk4_fourth_order_on_linear_ode():
    # x' = A x + b u has the closed form x(t) = expm(A t) x0 + ...; use a rotation with damping
    a = jnp.array([[-0.1, 1.0], [-1.0, -0.1]])
    f = lambda x, u: a @ x  # noqa: E731
    x0 = jnp.array([1.0, 0.0])
    t_end = 2.0
    exact = jax.scipy.linalg.expm(a * t_end) @ x0
    errors = []
    for n in (10, 20, 40, 80):
        h = t_end / n
        x = x0
        for _ in range(n):
            x = rk4_step(f, x, None, h)
        errors.append(float(jnp.linalg.norm(x - exact)))
    order = np.polyfit(np.log([t_end / n for n in (10, 20, 40, 80)]), np.log(errors), 1)[0]
    assert 3.8 < order < 4.2


@pytest.mark.parametrize("cls", [Car, Drone, DoublePendulum])
def test_reference_and_starts_lie_in_the_boxes(cls):
    s = cls()
    np.testing.assert_allclose(s.vector_field(s.x_ref, s.u_ref), 0.0, atol=1e-12)
    assert bool(s.state_box.contains(s.x_ref)) and bool(s.control_box.contains(s.u_ref))
    assert bool(jnp.all(s.state_box.contains(s.sample_initial(jax.random.PRNGKey(0), 100))))


def test_car_field_by_hand_at_a_moving_state():
    x, u = jnp.array([1.0, -2.0, 0.7, 1.5]), jnp.array([0.3, -0.4])
    want = [1.5 * np.cos(0.7), 1.5 * np.sin(0.7), -0.4, 0.3]
    np.testing.assert_allclose(Car().vector_field(x, u), want, rtol=1e-12)


def test_drone_accelerations_by_hand_at_a_tilted_attitude():
    """z points down: v' = [-F sin theta, F cos theta sin phi, g - F cos theta cos phi]. At phi = 0.3,
    theta = -0.2 the thrust tilts forward in x and sideways in y, with these signs."""
    from contractlearn.systems.drone import GRAVITY

    force, phi, theta = 12.0, 0.3, -0.2
    x = jnp.array([0.0, 0.0, 0.0, 0.5, -0.25, 0.1, force, phi, theta, 1.0])
    u = jnp.array([1.0, 2.0, -3.0, 0.5])
    f = np.asarray(Drone().vector_field(x, u))
    np.testing.assert_allclose(f[:3], [0.5, -0.25, 0.1], rtol=1e-12)  # p' = v
    np.testing.assert_allclose(f[3], -12.0 * np.sin(-0.2), rtol=1e-12)  # +2.384: theta < 0 pushes along +x
    np.testing.assert_allclose(f[4], 12.0 * np.cos(-0.2) * np.sin(0.3), rtol=1e-12)  # +3.467: phi > 0 pushes +y
    np.testing.assert_allclose(f[5], GRAVITY - 12.0 * np.cos(-0.2) * np.cos(0.3), rtol=1e-12)
    np.testing.assert_allclose(f[6:], u, rtol=1e-12)
    assert f[3] > 0 and f[4] > 0


def test_pendulum_reference_input_holds_the_arms_by_an_independent_statics():
    """Statics of two point masses on rods, absolute angles from the downward vertical: the elbow
    carries m2 g l2 sin theta2, the shoulder both arms' weight, (m1 + m2) g l1 sin theta1 + elbow."""
    s = DoublePendulum()
    g, (t1, t2) = 9.81, (np.pi / 6, np.pi / 4)
    elbow = s.m2 * g * s.l2 * np.sin(t2)
    shoulder = (s.m1 + s.m2) * g * s.l1 * np.sin(t1) + elbow
    np.testing.assert_allclose(np.asarray(s.x_ref), [t1, t2, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s.tau_max * np.tanh(np.asarray(s.u_ref)), [shoulder, elbow], rtol=1e-9)


def test_pendulum_holds_with_gravity_compensation():
    s = DoublePendulum()
    torque = s.tau_max * jnp.tanh(s.u_ref)
    assert float(jnp.min(jnp.abs(torque))) > 1.0  # the held configuration needs real torque


def test_unforced_pendulum_conserves_energy():
    s = DoublePendulum()
    x = jnp.array([1.0, -0.5, 0.0, 0.0])
    e0 = s.energy(x)

    def body(x, _):
        x = s.step(x, jnp.zeros(2))
        return x, s.energy(x)

    _, energies = jax.lax.scan(body, x, None, length=100)  # 10 s
    assert float(jnp.max(jnp.abs(energies - e0)) / jnp.abs(e0)) < 1e-3


def test_drone_thrust_enters_vertical_acceleration():
    s = Drone()
    x = s.x_ref.at[6].set(2 * 9.81)
    assert float(s.vector_field(x, jnp.zeros(4))[5]) == pytest.approx(9.81 - 2 * 9.81)


def test_systems_work_under_jit_and_vmap():
    s = Drone()
    xs = s.sample_initial(jax.random.PRNGKey(1), 8)
    out = jax.jit(jax.vmap(s.step, in_axes=(0, None)))(xs, s.u_ref)
    assert out.shape == (8, 10)


def test_box_rejects_bad_bounds():
    with pytest.raises(ValueError):
        Box([1.0], [0.0])
