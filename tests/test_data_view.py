"""The learned methods see only the data: u_r estimated from the model, and a poisoned true system that
changes nothing they train or plan with."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn.equilibrium import data_view, estimate_u_ref
from contractlearn.study import RunFolder, StudyConfig, run_study
from contractlearn.systems import Box, Car, NoTrueDynamics, define_system
from random_episodes import random_input_episodes


def test_estimate_is_the_least_squares_input_of_an_affine_model():
    """x+ = A x + B u + c: the u minimising ||x+ - x_r|| at x_r is the least-squares solution of
    B u = x_r - A x_r - c (inside U here)."""
    rng = np.random.default_rng(0)
    a, b, c = rng.normal(size=(3, 3)), rng.normal(size=(3, 2)), rng.normal(size=3)
    x_r = np.array([0.3, -0.2, 0.5])
    model = lambda x, u: jnp.asarray(a) @ x + jnp.asarray(b) @ u + jnp.asarray(c)  # noqa: E731
    want, *_ = np.linalg.lstsq(b, x_r - a @ x_r - c, rcond=None)
    est = estimate_u_ref(model, x_r, Box(-10 * np.ones(2), 10 * np.ones(2)))
    np.testing.assert_allclose(est.u_ref, want, atol=1e-6)
    np.testing.assert_allclose(est.residual, np.linalg.norm(a @ x_r + b @ want + c - x_r), rtol=1e-6)
    # a box that excludes it: the estimate stays in U, on the bound
    tight = estimate_u_ref(model, x_r, Box(want - 2.0, want - 1.0))
    assert np.all(np.asarray(tight.u_ref) <= want - 1.0 + 1e-12)


def _car_twin():
    """The built-in car as a user-defined system, so that its field and u_r can be poisoned."""
    c = Car()
    # a plain function: a bound method of a module would carry the module's arrays into a static field
    return define_system("car", lambda x, u: c.vector_field(x, u), state_box=c.state_box, control_box=c.control_box, x_ref=c.x_ref,
                         u_ref=c.u_ref, initial_box=c.initial_box, angle_indices=c.angle_indices,
                         position_indices=c.position_indices, state_names=c.state_names)


@pytest.mark.heavy(seconds=130)
def test_poisoned_true_system_changes_no_policy_and_no_mpc_plan(tmp_path):
    clean = _car_twin()
    data = random_input_episodes(clean, episodes=8)
    nan_field = lambda x, u: jnp.full_like(x, jnp.nan)  # noqa: E731
    poisoned = dataclasses.replace(clean, fn=nan_field, u_ref=jnp.full_like(clean.u_ref, jnp.nan))
    assert not np.isfinite(np.asarray(poisoned.step(clean.x_ref, clean.u_ref))).any()

    # the policies of the study, the paper loss and the rate variant (whose hinge evaluates the closed
    # loop's Jacobian); MPC, which needs no training, is checked below on the study's data view
    config = StudyConfig.smoke().replace(baselines=(), family_systems=(), methods=("contraction", "contraction_rate"))
    runs = {}
    for label, system in (("clean", clean), ("poisoned", poisoned)):
        run_study([system], config, tmp_path / label, dataset=data)
        runs[label] = RunFolder(tmp_path / label / "car")
    for method in config.methods:
        a = (runs["clean"].policy(method) / "policy.eqx").read_bytes()
        b = (runs["poisoned"].policy(method) / "policy.eqx").read_bytes()
        assert a == b, method
    # MPC plans from (data view, model, settings) alone (MPCController.for_system): the models are the
    # same bytes, and so are the views, which have no dynamics to call
    models = [(runs[label].dynamics() / "model.eqx").read_bytes() for label in runs]
    assert models[0] == models[1]
    views = []
    for label, system in (("clean", clean), ("poisoned", poisoned)):
        view, estimate = data_view(system, runs[label].load_dynamics(system))
        assert np.all(np.isfinite(estimate.u_ref))
        views.append(view)
    assert views[0].describe() == views[1].describe()
    with pytest.raises(NoTrueDynamics):
        views[1].step(clean.x_ref, views[1].u_ref)
    # and the plans themselves: MPC on each view and learned model gives the same first inputs
    from contractlearn.mpc import MPCConfig, MPCController

    x0s = np.asarray(clean.initial_box.sample(jax.random.PRNGKey(5), 4))
    plans = []
    for label, view in zip(("clean", "poisoned"), views):
        ctrl = MPCController.for_system(view, runs[label].load_dynamics(view), MPCConfig(horizon=5, max_iter=2))
        plans.append(np.asarray(ctrl.act(ctrl.reset(x0s), x0s)[0]))
    assert np.all(np.isfinite(plans[0]))
    np.testing.assert_array_equal(plans[0], plans[1])


@pytest.mark.heavy(seconds=60)
def test_poisoned_true_system_changes_nothing_trained_on_data_it_generated(tmp_path):
    """The generated-data path: iLQR data made by the clean twin (the data stage's key names the system
    and the generator's settings, not its field), then a study of the poisoned system on that run folder.
    The data are taken from the cache, not regenerated from NaN, and the model and policy are the same
    bytes as the clean study's: nothing after the data reads the true field or its u_r."""
    import shutil

    clean = _car_twin()
    nan_field = lambda x, u: jnp.full_like(x, jnp.nan)  # noqa: E731
    poisoned = dataclasses.replace(clean, fn=nan_field, u_ref=jnp.full_like(clean.u_ref, jnp.nan))
    config = StudyConfig.smoke().replace(baselines=(), family_systems=(), methods=("contraction",))
    run_study([clean], config, tmp_path / "clean")
    shutil.copytree(tmp_path / "clean" / "car" / "data", tmp_path / "poisoned" / "car" / "data")
    data_before = (tmp_path / "poisoned" / "car" / "data" / "dataset.npz").read_bytes()
    run_study([poisoned], config, tmp_path / "poisoned")
    runs = {label: RunFolder(tmp_path / label / "car") for label in ("clean", "poisoned")}
    assert (runs["poisoned"].data / "dataset.npz").read_bytes() == data_before  # loaded, not regenerated
    assert np.isfinite(np.load(runs["poisoned"].data / "dataset.npz")["states"]).all()
    for part in (runs["clean"].dynamics() / "model.eqx", runs["clean"].policy("contraction") / "policy.eqx"):
        twin = runs["poisoned"].path / part.relative_to(runs["clean"].path)
        assert part.read_bytes() == twin.read_bytes(), part.name


def test_the_studys_u_r_estimate_is_made_once_per_model_and_kept_beside_it(tmp_path, monkeypatch):
    """Every job on a learned model needs its data view; the estimate is made once, kept in the model's
    folder under the model's stage key, and made again for another model or an unreadable file."""
    import types

    import contractlearn.equilibrium as equilibrium
    from contractlearn.study.inputs import data_view_of

    car = Car()
    rng = np.random.default_rng(1)
    a, b = np.eye(4) + 0.01 * rng.normal(size=(4, 4)), rng.normal(size=(4, 2))
    want = np.array([0.5, -0.3])  # inside U; x_r is a fixed point under it
    c = np.asarray(car.x_ref) - a @ np.asarray(car.x_ref) - b @ want
    model = lambda x, u: jnp.asarray(a) @ x + jnp.asarray(b) @ u + jnp.asarray(c)  # noqa: E731
    calls = []
    real = equilibrium.estimate_u_ref
    monkeypatch.setattr(equilibrium, "estimate_u_ref", lambda *args, **kw: calls.append(1) or real(*args, **kw))

    stage = types.SimpleNamespace(folder=tmp_path, key="model-a")
    view, est = data_view_of(car, model, stage, seed=0)
    again_view, again = data_view_of(car, model, stage, seed=0)
    assert len(calls) == 1 and (tmp_path / "equilibrium.json").exists()
    assert again == est and np.array_equal(np.asarray(again_view.u_ref), np.asarray(view.u_ref))
    np.testing.assert_allclose(est.u_ref, want, atol=1e-5)
    assert est.distance_to_true is not None  # compared with the true u_r for the report, as data_view does

    data_view_of(car, model, types.SimpleNamespace(folder=tmp_path, key="model-b"), seed=0)  # another model
    data_view_of(car, model, stage, seed=1)  # another seed
    (tmp_path / "equilibrium.json").write_text("{not json")
    data_view_of(car, model, stage, seed=0)
    assert len(calls) == 4
