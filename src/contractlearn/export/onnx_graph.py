"""The policy u(x), and the metric Theta(x) if asked, as an ONNX model (the ``onnx`` extra).

The graph is written with the ``onnx`` package's helpers, node by node, because the network is small
and fixed: an MLP of the box-scaled state with tanh layers. A converter (jax2onnx) would bring flax,
orbax and tensorstore into the install for the same dozen nodes (docs/byo.md).

Inputs and outputs, batch dimension ``batch`` free:

* ``x``: ``[batch, n]``, the state in the system's units; or, for a policy exported with an
  ``observation`` (:class:`contractlearn.circles.CircleCoordinates`), ``o``: ``[batch, n_obs]``, the
  robot's observation, each (cos, sin) pair turned into its angle in the graph (an atan2 of Atan and
  Where nodes: ONNX has no atan2);
* ``u``: ``[batch, m]``, the control, in the open box U;
* ``theta`` (with the metric): ``[batch, 2n, n]``.

The float type is float64 by default: the precision in which contractlearn's controllers run a policy,
so the graph computes the controller the study evaluated (to about 1e-14). float32 is the precision
the networks train in; there the graph and JAX differ by a few ulp, since onnxruntime's float32 tanh
and XLA's are different approximations (docs/byo.md). With exact equilibrium the offset v(x_r) is
one constant, computed by the same network in JAX at the graph's precision, so the graph holds no
second pass through the MLP.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._io import atomic_path
from ..errors import MissingExtra

#: The ONNX opset: every op used (MatMul, Add, Sub, Mul, Div, Tanh, Reshape, Concat, Expand, Shape,
#: Gather, Atan, Sin, Cos, Cast, Where, Less, GreaterOrEqual) has had its present form since opset 13.
OPSET = 17


def require_onnx():
    try:
        import onnx  # noqa: F401
    except ImportError as exc:
        raise MissingExtra("onnx", "onnx") from exc


class _Graph:
    """Nodes and constants of one graph, with fresh names."""

    def __init__(self, dtype):
        from onnx import helper

        self.helper, self.dtype = helper, np.dtype(dtype)
        self.nodes, self.initializers, self._count = [], [], 0

    def name(self, stem: str) -> str:
        self._count += 1
        return f"{stem}_{self._count}"

    def const(self, value, stem: str = "c", dtype=None) -> str:
        from onnx import numpy_helper

        name = self.name(stem)
        self.initializers.append(numpy_helper.from_array(np.asarray(value, dtype or self.dtype), name))
        return name

    def op(self, kind: str, *inputs: str, stem: str | None = None, **attrs) -> str:
        out = self.name(stem or kind.lower())
        self.nodes.append(self.helper.make_node(kind, list(inputs), [out], **attrs))
        return out

    def atan2(self, y: str, x: str) -> str:
        """atan2(y, x): Atan(y / x), shifted by +-pi where x < 0 (ONNX has no atan2). onnxruntime has no
        float64 Atan, so a float64 graph takes the float32 angle t0 and refines it once with its float64
        Sin and Cos: t = t0 + r - r^3 / 3, r = (y cos t0 - x sin t0) / (x cos t0 + y sin t0), exact to
        rounding since |r| ~ 1e-7."""
        f32 = np.float32
        y32, x32 = (self.op("Cast", v, to=1) for v in (y, x)) if self.dtype == np.float64 else (y, x)
        base = self.op("Atan", self.op("Div", y32, x32))
        shift = self.op("Where", self.op("GreaterOrEqual", y32, self.const(0.0, "zero", f32)),
                        self.const(np.pi, "pi", f32), self.const(-np.pi, "minus_pi", f32))
        t0 = self.op("Where", self.op("Less", x32, self.const(0.0, "zero", f32)), self.op("Add", base, shift), base)
        if self.dtype != np.float64:
            return t0
        t0 = self.op("Cast", t0, to=11)
        c, s = self.op("Cos", t0), self.op("Sin", t0)
        r = self.op("Div", self.op("Sub", self.op("Mul", y, c), self.op("Mul", x, s)),
                    self.op("Add", self.op("Mul", x, c), self.op("Mul", y, s)))
        cube = self.op("Div", self.op("Mul", r, self.op("Mul", r, r)), self.const(3.0, "three"))
        return self.op("Add", t0, self.op("Sub", r, cube))

    def state_of(self, o: str, observation) -> str:
        """The state (columns of ``o``, each (cos, sin) pair an angle), named ``x``."""
        sin_of = dict(observation.pairs)
        column = lambda i: self.op("Gather", o, self.const([i], f"col{i}", np.int64), axis=1)  # noqa: E731
        cols = [self.atan2(column(sin_of[i]), column(i)) if i in sin_of else column(i) for i in observation.kept]
        self.nodes.append(self.helper.make_node("Concat", cols, ["x"], axis=1))
        return "x"

    def mlp(self, layers, z: str, stem: str) -> str:
        for i, layer in enumerate(layers):
            z = self.op("MatMul", z, self.const(np.asarray(layer.weight).T, f"{stem}_w{i}"))
            z = self.op("Add", z, self.const(np.asarray(layer.bias), f"{stem}_b{i}"))
            if i < len(layers) - 1:
                z = self.op("Tanh", z)
        return z


def export_onnx(policy, out: str | os.PathLike, metric=None, dtype=np.float64, observation=None) -> Path:
    """Write ``out`` (an ``.onnx`` file) computing u(x), and Theta(x) if ``metric`` is given; with
    ``observation``, of the robot's observation ``o`` instead of x."""
    require_onnx()
    import onnx
    from onnx import TensorProto, helper

    from ..policy import cast_floats

    out = Path(out)
    g = _Graph(dtype)
    elem = {np.dtype(np.float32): TensorProto.FLOAT, np.dtype(np.float64): TensorProto.DOUBLE}[g.dtype]
    n, m = int(policy.x_ref.shape[0]), int(policy.u_center.shape[0])
    scaling = policy.scaling
    if observation is not None:
        g.state_of("o", observation)
    z = g.op("Div", g.op("Sub", "x", g.const(scaling.center, "x_center")), g.const(scaling.half_width, "x_half"),
             stem="z")
    v = g.mlp(policy.mlp.layers, z, "policy")
    offset = np.asarray(policy.v_ref, np.float64)
    if policy.exact_equilibrium:
        import jax.numpy as jnp

        # v(x_r) by the network at the graph's precision, as the JAX policy computes it at run time
        net = cast_floats(policy, jnp.dtype(g.dtype))
        offset = np.asarray(net.v_ref) - np.asarray(net.mlp(net.scaling.to_scaled(net.x_ref)))
    v = g.op("Add", v, g.const(offset, "v_offset"))
    u = g.op("Mul", g.const(policy.u_half, "u_half"), g.op("Tanh", v))
    u = g.op("Add", g.const(policy.u_center, "u_center"), u)
    g.nodes.append(helper.make_node("Identity", [u], ["u"]))
    outputs = [helper.make_tensor_value_info("u", elem, ["batch", m])]
    if metric is not None:
        a = g.op("Tanh", g.mlp(metric.state_mlp().layers, z, "metric"))
        a = g.op("Reshape", a, g.const([-1, n, n], "shape_a", np.int64))
        top = g.op("Mul", a, g.const(metric.gamma, "gamma"))
        batch = g.op("Slice", g.op("Shape", "x"), g.const([0], "s0", np.int64), g.const([1], "s1", np.int64))
        shape = g.op("Concat", batch, g.const([n, n], "nn", np.int64), axis=0)
        low = g.op("Expand", g.const(metric.w_lb * np.eye(n)[None], "w_lb_eye"), shape)
        g.nodes.append(helper.make_node("Concat", [top, low], ["theta"], axis=1))
        outputs.append(helper.make_tensor_value_info("theta", elem, ["batch", 2 * n, n]))
    inputs = ([helper.make_tensor_value_info("x", elem, ["batch", n])] if observation is None else
              [helper.make_tensor_value_info("o", elem, ["batch", observation.n_obs])])
    graph = helper.make_graph(g.nodes, "contractlearn_policy", inputs, outputs, g.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="contractlearn")
    model.ir_version = min(model.ir_version, 10)  # readable by onnxruntime releases of the last two years
    onnx.checker.check_model(model, full_check=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        onnx.save_model(model, str(tmp))
    return out


def verify_onnx(path: str | os.PathLike, policy, metric, states: np.ndarray, observation=None) -> dict[str, float]:
    """Largest differences on ``states`` between the ONNX model, run by onnxruntime, and the JAX
    networks at the model's precision (fed the observations of ``states``, with ``observation``)."""
    try:
        import onnxruntime as ort
    except ImportError as exc:
        raise MissingExtra("onnx", "onnxruntime") from exc
    import jax
    import jax.numpy as jnp

    from ..policy import cast_floats

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    dtype = np.float32 if session.get_inputs()[0].type == "tensor(float)" else np.float64
    from . import deployed

    if observation is not None:
        states = np.asarray(observation.to_observation(np.asarray(states, np.float64)))
    xs = np.asarray(states, dtype)
    feed = {session.get_inputs()[0].name: xs}
    outs = dict(zip([o.name for o in session.get_outputs()], session.run(None, feed)))
    policy, metric = deployed(policy, observation), None if metric is None else deployed(metric, observation)
    net = cast_floats(policy, jnp.dtype(dtype))
    report = {"u_max_abs_diff": float(np.max(np.abs(outs["u"] - np.asarray(jax.vmap(net)(xs))))),
              "points": int(len(xs)), "dtype": np.dtype(dtype).name}
    if metric is not None and "theta" in outs:
        met = cast_floats(metric, jnp.dtype(dtype))
        report["theta_max_abs_diff"] = float(np.max(np.abs(outs["theta"] - np.asarray(jax.vmap(met)(xs)))))
    return report
