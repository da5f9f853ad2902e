"""(cos, sin) observations: found, turned into angles, and read back by the deployed policy."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from contractlearn.circles import CircleCoordinates, ObservationPolicy, detect_circle_pairs
from contractlearn.data.resolve import open_dataset
from contractlearn.errors import InputError
from contractlearn.systems import DataSystem
from independent_sims import torque_limited_pendulum, write_pendulum_csv


def test_detects_only_true_circle_pairs():
    rng = np.random.default_rng(0)
    th = rng.uniform(-math.pi, math.pi, 500)
    v = rng.uniform(-1, 1, 500)
    obs = np.stack([v, np.cos(th), rng.normal(size=500), np.sin(th)], axis=1)
    assert detect_circle_pairs(obs) == ((1, 3),)
    # a constant pair (1, 0) on the circle is no angle the data show; noise of 1e-2 breaks the identity
    assert detect_circle_pairs(np.stack([np.ones(50), np.zeros(50)], axis=1)) == ()
    assert detect_circle_pairs(np.stack([np.cos(th), np.sin(th) + 1e-2], axis=1)) == ()


def test_round_trip_and_wrapped_angles():
    c = CircleCoordinates(4, ((1, 3),))
    assert (c.n, c.kept, c.angle_indices) == (3, (0, 1, 2), (1,))
    x = np.array([[0.5, math.pi - 0.01, -2.0], [0.1, -math.pi + 0.01, 3.0]])
    o = c.to_observation(x)
    np.testing.assert_allclose(o[:, 1] ** 2 + o[:, 3] ** 2, 1.0)
    np.testing.assert_allclose(c.to_state(o), x, atol=1e-12)
    np.testing.assert_allclose(np.asarray(c.to_state(jnp.asarray(o))), x, atol=1e-6)
    assert CircleCoordinates.from_json(c.to_json()) == c
    with pytest.raises(ValueError):
        CircleCoordinates(3, ((0, 1), (1, 2)))


def test_dataset_only_mode_trains_in_the_angle_and_the_policy_reads_observations(tmp_path):
    path = write_pendulum_csv(tmp_path / "cs.csv", torque_limited_pendulum(episodes=12, steps=60))
    checked = open_dataset(path, None, None, data_only=True, accept_reference=True)  # short episodes: few settle
    system, ds = checked.system, checked.dataset
    assert any("cos^2 + sin^2 = 1 is conserved" in n for n in checked.notes)
    assert (system.n, system.angle_indices, ds.n) == (2, (0,), 2)
    np.testing.assert_allclose(np.asarray(system.state_box.low)[0], -math.pi)
    # the states are the angle and the velocity of the simulation, wrapped
    th, om, _ = torque_limited_pendulum(episodes=12, steps=60)[0]
    np.testing.assert_allclose(ds.states[:5, 0], (th[:5] + math.pi) % (2 * math.pi) - math.pi, atol=1e-9)
    np.testing.assert_allclose(ds.states[:5, 1], om[:5], atol=1e-9)
    # the card keeps how to read the observation, and loads as the same system
    again = DataSystem.from_card(system.describe())
    assert again.observation == system.observation and again.angle_indices == (0,)
    # a policy of (theta, omega) deployed on (cos, sin, omega)
    policy = ObservationPolicy(lambda x: x[:1] * 2.0, system.observation)
    assert float(policy(jnp.asarray([math.cos(0.3), math.sin(0.3), 0.0]))[0]) == pytest.approx(0.6, rel=1e-6)


def test_a_card_can_declare_pairs_and_bad_pairs_name_the_field(tmp_path):
    card = {"state_box": {"low": [-1, -1, -8], "high": [1, 1, 8]}, "control_box": {"low": [-2], "high": [2]},
            "x_ref": [1, 0, 0], "circle_pairs": [[0, 1]]}
    assert DataSystem.from_card(card).circle_pairs == ((0, 1),)
    with pytest.raises(InputError, match="circle_pairs"):
        DataSystem.from_card({**card, "circle_pairs": [[0, 0]]})
    with pytest.raises(InputError, match="circle_pairs"):
        DataSystem.from_card({**card, "circle_pairs": [[0, 5]]})


def test_a_pair_box_that_cuts_the_circle_cuts_the_angle_of_x0(tmp_path):
    """X0 of cos theta in [cos 2.5, 1] is |theta| <= 2.5: the converted X0 is that arc, cut to where the
    data start; a pair box of the whole circle leaves the data's range."""
    import json

    from contractlearn.systems import make_system

    path = write_pendulum_csv(tmp_path / "cs.csv", torque_limited_pendulum(episodes=24, steps=40, start_angle=3.1))
    base = {"state_box": {"low": [-1.05, -1.05, -9], "high": [1.05, 1.05, 9]}, "control_box": {"low": [-2], "high": [2]},
            "x_ref": [1, 0, 0], "circle_pairs": [[0, 1]], "dt": 0.05}
    cards = {"arc": {"low": [math.cos(2.5), -1, -1], "high": [1, 1, 1]}, "circle": {"low": [-1, -1, -1], "high": [1, 1, 1]}}
    first_angles = np.array([(th[0] + math.pi) % (2 * math.pi) - math.pi
                             for th, _, _ in torque_limited_pendulum(episodes=24, steps=40, start_angle=3.1)])
    for name, x0 in cards.items():
        card = tmp_path / f"{name}.json"
        card.write_text(json.dumps({**base, "initial_box": x0}))
        checked = open_dataset(path, str(card), make_system, data_only=True, accept_reference=True)
        low, high = np.asarray(checked.system.initial_box.low), np.asarray(checked.system.initial_box.high)
        want_low, want_high = first_angles.min(), first_angles.max()
        if name == "arc":
            want_low, want_high = max(want_low, -2.5), min(want_high, 2.5)
        assert low[0] == pytest.approx(want_low, abs=1e-3) and high[0] == pytest.approx(want_high, abs=1e-3)
        np.testing.assert_allclose([low[1], high[1]], [-1, 1])
    assert first_angles.min() < -2.5 or first_angles.max() > 2.5  # the data start beyond the arc: the cut shows


def test_exported_policies_read_the_observations(tmp_path):
    """NumPy and ONNX exports of a policy trained in angle coordinates take the robot's (cos, sin, omega)
    and agree with ObservationPolicy, also for angles near +-pi (where atan2 changes branch)."""
    import jax

    from contractlearn.export import export_numpy, verify_numpy
    from contractlearn.export import runtime
    from contractlearn.policy import ContractionMetric, Policy

    path = write_pendulum_csv(tmp_path / "cs.csv", torque_limited_pendulum(episodes=12, steps=60))
    system = open_dataset(path, None, None, data_only=True, accept_reference=True).system
    policy = Policy(system, key=jax.random.PRNGKey(0))
    policy = jax.tree_util.tree_map(lambda a: a * 30 if hasattr(a, "ndim") and a.ndim == 2 else a, policy)  # not flat
    metric = ContractionMetric(system, key=jax.random.PRNGKey(1))
    states = np.stack([np.concatenate([np.linspace(-math.pi, math.pi - 1e-9, 400), [math.pi - 1e-6, -math.pi]]),
                       np.linspace(-3, 3, 402)], axis=1)
    export_numpy(policy, tmp_path / "np", metric, observation=system.observation)
    check = verify_numpy(tmp_path / "np", policy, metric, states, system.observation)
    assert check["u_vs_float64_jax"] < 1e-12 and check["theta_vs_float64_jax"] < 1e-12
    exported = runtime.load(tmp_path / "np" / "policy.npz")
    obs = system.observation.to_observation(states)
    np.testing.assert_allclose(exported.state(obs)[:, 1], states[:, 1])
    assert np.ptp(exported(obs)) > 0.1  # the policy is not constant, so the comparison means something
    onnx_graph = pytest.importorskip("contractlearn.export.onnx_graph")
    pytest.importorskip("onnxruntime")
    file = onnx_graph.export_onnx(policy, tmp_path / "p.onnx", metric, observation=system.observation)
    check = onnx_graph.verify_onnx(file, policy, metric, states, system.observation)
    assert check["u_max_abs_diff"] < 1e-12 and check["theta_max_abs_diff"] < 1e-12


def test_a_linear_quantity_the_data_conserve_is_found_and_named(tmp_path):
    """Transitions that keep x0 + 2 x1 constant (the input moves only x0 - 2 x1 and x2) give the note;
    data whose inputs move every direction give none."""
    from contractlearn.invariants import conserved_directions

    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3))
    step = rng.normal(size=(500, 2))
    d = step[:, :1] * np.array([[2.0, -1.0, 0.0]]) + step[:, 1:] * np.array([[0.0, 0.0, 1.0]])
    found = conserved_directions(x, x + d)
    assert len(found) == 1
    np.testing.assert_allclose(np.abs(found[0]), np.array([1.0, 2.0, 0.0]) / math.sqrt(5), atol=1e-9)
    assert conserved_directions(x, x + rng.normal(size=(500, 3))) == []
    # an angle's wrap is no change: theta from pi - 0.01 to -pi + 0.01 moves it by 0.02, conserving nothing
    th = np.full((4, 1), math.pi - 0.01)
    assert conserved_directions(np.hstack([th, x[:4, :1]]), np.hstack([th - 2 * math.pi + 0.02, x[4:8, :1]]),
                                angle_indices=(0,)) == []
