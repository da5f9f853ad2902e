"""ONNX export: the graph, run by onnxruntime, computes the JAX policy and metric."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("onnxruntime")

from contractlearn.cli import app  # noqa: E402
from contractlearn.export.onnx_graph import export_onnx, verify_onnx  # noqa: E402
from contractlearn.policy import ContractionMetric, Policy, cast_floats, save_policy  # noqa: E402
from contractlearn.systems import Drone  # noqa: E402


def _networks(system, seed=0):
    kp, km, kw = jax.random.split(jax.random.PRNGKey(seed), 3)
    policy = Policy(system, key=kp)
    # a last layer of full size, so that u varies over the whole box U (the initial policy is near u_r)
    w = policy.mlp.layers[-1].weight
    policy = eqx.tree_at(lambda p: p.mlp.layers[-1].weight, policy, jax.random.normal(kw, w.shape, w.dtype) * 0.2)
    return policy, ContractionMetric(system, key=km)


def _run(path, xs):
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(None, {"x": xs})


def test_float64_graph_is_the_float64_policy_and_metric(tmp_path):
    system = Drone()
    policy, metric = _networks(system)
    path = export_onnx(policy, tmp_path / "p.onnx", metric)  # float64, the default
    xs = np.asarray(system.state_box.sample(jax.random.PRNGKey(1), 2048))
    u, theta = _run(path, xs)
    pol64, met64 = cast_floats(policy, jnp.float64), cast_floats(metric, jnp.float64)
    assert u.shape == (2048, system.m) and theta.shape == (2048, 2 * system.n, system.n)
    np.testing.assert_allclose(u, np.asarray(jax.vmap(pol64)(xs)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(theta, np.asarray(jax.vmap(met64)(xs)), rtol=0, atol=1e-12)
    # the metric's lower block is w_lb I at every state, and u spans much of U (not a constant graph)
    np.testing.assert_array_equal(theta[:, system.n:], np.broadcast_to(metric.w_lb * np.eye(system.n), (2048, 10, 10)))
    assert np.ptp(u, axis=0).min() > 0.5
    # exact equilibrium: u(x_r) = u_r, at the policy's own (float32-rounded) x_r
    (u_ref,), _ = _run(path, np.asarray(policy.x_ref, np.float64)[None])
    np.testing.assert_allclose(u_ref, np.asarray(system.u_ref), atol=1e-12)


def test_float32_graph_is_within_a_few_ulp_of_the_float32_policy(tmp_path):
    system = Drone()
    policy, metric = _networks(system, seed=3)
    path = export_onnx(policy, tmp_path / "p.onnx", metric, dtype=np.float32)
    xs = np.asarray(system.state_box.sample(jax.random.PRNGKey(2), 2048), np.float32)
    check = verify_onnx(path, policy, metric, xs)
    assert check["dtype"] == "float32" and check["points"] == 2048
    # the two runtimes' float32 tanh differ by a few ulp; one ulp of the largest |u| (5) is 4.8e-7
    assert check["u_max_abs_diff"] < 8 * np.spacing(np.float32(5.0))
    assert check["theta_max_abs_diff"] < 8 * np.spacing(np.float32(1.0))
    # and the graph is as accurate as the JAX float32 policy: against the exact (float64) network, its
    # error is that of float32 arithmetic, whichever runtime does it
    (u32,) = _run(export_onnx(policy, tmp_path / "u.onnx", dtype=np.float32), xs)
    exact = np.asarray(jax.vmap(cast_floats(policy, jnp.float64))(xs.astype(np.float64)))
    jax_error = np.abs(np.asarray(jax.vmap(policy)(xs)) - exact).max()
    assert 0 < jax_error < 1e-5 and np.abs(u32 - exact).max() < 2 * jax_error


def test_export_command_writes_onnx_without_the_metric(tmp_path):
    system = Drone()
    policy, metric = _networks(system)
    save_policy(tmp_path / "run" / "policy", policy, metric, system)
    result = CliRunner().invoke(app, ["export", "--run", str(tmp_path / "run"), "--format", "onnx", "--no-metric",
                                      "--precision", "float32", "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert "onnxruntime" in result.output
    xs = np.asarray(system.initial_box.sample(jax.random.PRNGKey(0), 64), np.float32)
    outs = _run(tmp_path / "out" / "policy.onnx", xs)
    assert len(outs) == 1  # u only
    np.testing.assert_allclose(outs[0], np.asarray(jax.vmap(policy)(xs)), atol=8 * np.spacing(np.float32(5.0)))
    bad = CliRunner().invoke(app, ["export", "--run", str(tmp_path / "run"), "--format", "onnx",
                                   "--precision", "float16"])
    assert bad.exit_code != 0 and "is not one of" in bad.output and "float32" in bad.output


def test_a_constant_metric_exports_as_the_same_constant(tmp_path):
    """A constant metric reads no state; exported, both graphs give its one matrix at every state."""
    from contractlearn.export import export_numpy, verify_numpy
    system = Drone()
    policy, _ = _networks(system)
    metric = ContractionMetric(system, constant=True, key=jax.random.PRNGKey(5))
    xs = np.asarray(system.state_box.sample(jax.random.PRNGKey(1), 256))
    _, theta = _run(export_onnx(policy, tmp_path / "p.onnx", metric), xs)
    want = np.asarray(cast_floats(metric, jnp.float64)(jnp.asarray(xs[0])))
    np.testing.assert_allclose(theta, np.broadcast_to(want, theta.shape), rtol=0, atol=1e-12)
    assert np.abs(want[: system.n]).max() > 0.01  # not a trivially zero block
    check = verify_numpy(export_numpy(policy, tmp_path / "np", metric), policy, metric, xs)
    assert check["theta_vs_float64_jax"] < 1e-12
