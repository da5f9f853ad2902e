"""Your own robot: a system from a JAX function, or from a card of boxes alone (dataset-only mode).

A *system spec*, accepted by every command's ``--system``, is one of

* a built-in name: ``car``, ``drone``, ``pendulum``;
* an import path ``package.module:attr`` or a file path ``path/to/robots.py:attr``, where ``attr`` is
  an :class:`~contractlearn.systems.AbstractSystem` or a function of no arguments that returns one
  (for example one built by :func:`define_system`);
* a system card, ``card.json``: the boxes and the reference only (the format of
  :meth:`AbstractSystem.describe`). Such a :class:`DataSystem` has no true dynamics; the pipeline
  then evaluates on the learned model and held-out data, and says what it cannot check.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any, Callable, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import ContractLearnError, InputError
from .base import AbstractSystem, Box


class SystemSpecError(ContractLearnError, ValueError):
    """A system spec that does not import, or a system that is malformed."""


class NoTrueDynamics(ContractLearnError, RuntimeError):
    """A :class:`DataSystem` was asked for the true dynamics it does not have."""


class CustomSystem(AbstractSystem):
    """A system given by a user function ``f(x, u)``: continuous time (``x' = f``, integrated by RK4
    with zero-order hold at ``dt``) or, with ``discrete=True``, the map ``x_{t+1} = f(x_t, u_t)``."""

    fn: Callable = eqx.field(static=True)
    state_box: Box
    control_box: Box
    initial_box: Box
    x_ref: Float[Array, " n"]
    u_ref: Float[Array, " m"]
    dt: float = eqx.field(static=True)
    horizon: int = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)
    name: str = eqx.field(static=True)
    state_names: tuple[str, ...] = eqx.field(static=True)
    control_names: tuple[str, ...] = eqx.field(static=True)
    angle_indices: tuple[int, ...] = eqx.field(static=True)
    position_indices: tuple[int, ...] = eqx.field(static=True)
    cost_weights: tuple[float, ...] = eqx.field(static=True)
    substeps: int = eqx.field(static=True)
    warm_start: Callable | None = eqx.field(static=True, default=None)
    parameter_shifts: tuple = eqx.field(static=True)

    def warm_start_control(self, x):
        return self.u_ref if self.warm_start is None else self.warm_start(x)

    def vector_field(self, x, u):
        if self.discrete:
            raise NoTrueDynamics(f"system {self.name!r} is discrete-time; use step(x, u)")
        return self.fn(x, u)

    def step(self, x, u):
        return self.fn(x, u) if self.discrete else super().step(x, u)


class DataSystem(AbstractSystem):
    """Boxes and a reference, without true dynamics: the system of dataset-only mode."""

    state_box: Box
    control_box: Box
    initial_box: Box
    x_ref: Float[Array, " n"]
    u_ref: Float[Array, " m"]
    dt: float = eqx.field(static=True)
    horizon: int = eqx.field(static=True)
    name: str = eqx.field(static=True)
    state_names: tuple[str, ...] = eqx.field(static=True)
    control_names: tuple[str, ...] = eqx.field(static=True)
    angle_indices: tuple[int, ...] = eqx.field(static=True)
    position_indices: tuple[int, ...] = eqx.field(static=True)
    #: How an inferred reference was found and checked (dataset-only mode), for the report.
    reference_note: str = eqx.field(static=True, default="")
    #: Observation columns (cos, sin) that are one angle each: the card asks for angle coordinates
    #: (:mod:`contractlearn.circles`); this system's states are still the observations.
    circle_pairs: tuple[tuple[int, int], ...] = eqx.field(static=True, default=())
    #: Set once converted: this system's states are angle coordinates of observations of this many
    #: columns with these pairs (how a deployed policy reads the robot's observation).
    observation_dim: int = eqx.field(static=True, default=0)
    observation_pairs: tuple[tuple[int, int], ...] = eqx.field(static=True, default=())
    has_true_dynamics: ClassVar[bool] = False

    @property
    def report_note(self) -> str:
        return self.reference_note

    def describe(self) -> dict:
        card = super().describe()
        extra = {"reference_note": self.reference_note, "circle_pairs": [list(p) for p in self.circle_pairs],
                 "observation_dim": self.observation_dim,
                 "observation_pairs": [list(p) for p in self.observation_pairs]}
        return {**card, **{k: v for k, v in extra.items() if v}}

    @property
    def observation(self):
        """The :class:`~contractlearn.circles.CircleCoordinates` from the robot's observations to these
        states, or ``None`` where the states are the observations."""
        from ..circles import CircleCoordinates

        return CircleCoordinates(self.observation_dim, self.observation_pairs) if self.observation_pairs else None

    def vector_field(self, x, u):
        raise NoTrueDynamics(f"system {self.name!r} is known only from data: it has no true dynamics")

    def step(self, x, u):
        raise NoTrueDynamics(f"system {self.name!r} is known only from data: it has no true dynamics")

    @classmethod
    def from_card(cls, card: dict[str, Any], source: str = "system card") -> "DataSystem":
        """Build from a card (the format of :meth:`AbstractSystem.describe`; docs/byo.md lists its fields).

        A field the card leaves out takes its default: X0 the middle half of X (as :func:`define_system`),
        u_r the centre of U, dt 0.1 s, a horizon of 100 steps, the name "data". With data at hand,
        :func:`contractlearn.data.resolve.system_for_data` first fills dt, the horizon, X0 and the name
        from the data (:func:`data_fields`)."""
        if not isinstance(card, dict):
            raise InputError(source, None, "expected a JSON object with state_box, control_box and x_ref")

        def box(key, required=True):
            b = card.get(key)
            if b is None and not required:
                return None
            if not (isinstance(b, dict) and "low" in b and "high" in b):
                raise InputError(source, key, 'expected {"low": [...], "high": [...]}')
            try:
                return Box(np.asarray(b["low"], float), np.asarray(b["high"], float))
            except (ValueError, TypeError) as exc:
                raise InputError(source, key, str(exc)) from None

        X, U = box("state_box"), box("control_box")
        X0 = box("initial_box", required=False) or _middle_half(X)
        x_ref = _vector(card.get("x_ref"), X.dim, source, "x_ref")
        u_ref = _vector(card.get("u_ref", list(np.asarray(U.center))), U.dim, source, "u_ref")
        for k in ("dt", "horizon"):
            if k in card and not (isinstance(card[k], (int, float)) and card[k] > 0):
                raise InputError(source, k, f"expected a positive number, got {card[k]!r}")
        return cls(state_box=X, control_box=U, initial_box=X0, x_ref=x_ref, u_ref=u_ref,
                   dt=float(card.get("dt", 0.1)), horizon=int(card.get("horizon", 100)),
                   name=str(card.get("name", "data")), state_names=tuple(card.get("state_names", ())),
                   control_names=tuple(card.get("control_names", ())),
                   angle_indices=_indices(card.get("angle_indices", ()), X.dim, source, "angle_indices"),
                   position_indices=_indices(card.get("position_indices", ()), X.dim, source, "position_indices"),
                   reference_note=str(card.get("reference_note", "")),
                   circle_pairs=_pairs(card.get("circle_pairs", ()), X.dim, source, "circle_pairs"),
                   observation_dim=int(card.get("observation_dim", 0)),
                   observation_pairs=_pairs(card.get("observation_pairs", ()), int(card.get("observation_dim", 0)),
                                            source, "observation_pairs"))

    @classmethod
    def infer(cls, dataset, name: str = "data", margin: float = 0.1, **overrides) -> "DataSystem":
        """Boxes from the data's ranges (widened by ``margin`` of each width; U exactly the inputs'
        range), X0 the box of the episodes' first states, x_r and u_r the mean final state and input unless
        given (dataset-only mode gives them: :func:`contractlearn.reference.infer_reference`)."""
        lo, hi = dataset.states.min(0), dataset.states.max(0)
        lo, hi = np.minimum(lo, dataset.next_states.min(0)), np.maximum(hi, dataset.next_states.max(0))
        w = np.maximum(hi - lo, 1e-6)
        ulo, uhi = dataset.controls.min(0), dataset.controls.max(0)
        uw = np.maximum(uhi - ulo, 1e-6)
        ulo, uhi = ulo - 0.01 * uw, uhi + 0.01 * uw  # inputs on the bound must map to a finite atanh
        lasts = np.stack([x[-1] for x, _ in dataset.episodes()])
        last_u = np.stack([u[-1] for _, u in dataset.episodes()])
        fields = {k: value for k, (value, _) in data_fields(dataset).items()}
        card = {"name": name, "state_box": {"low": lo - margin * w, "high": hi + margin * w},
                "control_box": {"low": ulo, "high": uhi}, "x_ref": lasts.mean(0),
                "u_ref": np.clip(last_u.mean(0), ulo, uhi), **fields, **overrides}
        return cls.from_card(json.loads(json.dumps(card, default=lambda a: np.asarray(a).tolist())), "inferred")


def data_fields(dataset) -> dict[str, tuple[Any, str]]:
    """The card fields a data set determines, each with where it came from: ``horizon`` (the median
    episode length), ``initial_box`` (the box of the episodes' first states) and, where the data carry a
    time column, ``dt`` (its median step)."""
    firsts = np.stack([x[0] for x, _ in dataset.episodes()])
    f_lo, f_hi = firsts.min(0), firsts.max(0)
    f_hi = np.where(f_hi - f_lo < 1e-9, f_lo + 1e-6, f_hi)
    fields = {"horizon": (int(np.median([len(u) for _, u in dataset.episodes()])), "the median episode length"),
              "initial_box": ({"low": f_lo.tolist(), "high": f_hi.tolist()}, "the box of the episodes' first states")}
    if isinstance(dataset.info.get("dt"), float):
        fields["dt"] = (dataset.info["dt"], "the median step of the data's time column")
    return fields


def read_card(path: str | Path) -> dict:
    """A system card's JSON object; errors name the file."""
    path = Path(path)
    try:
        card = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, None, "system card not found") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"not a readable JSON system card ({exc})") from None
    if not isinstance(card, dict):
        raise InputError(path, None, "expected a JSON object with state_box, control_box and x_ref")
    return card


def _middle_half(box: Box) -> Box:
    return Box(box.center - 0.5 * box.half_width, box.center + 0.5 * box.half_width)


def _vector(v, dim, source, field) -> jax.Array:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise InputError(source, field, f"expected a list of {dim} numbers, got {v!r}") from None
    if a.shape != (dim,):
        raise InputError(source, field, f"expected {dim} numbers, got shape {a.shape}")
    return jnp.asarray(a, jnp.float64)


def _indices(v, dim, source, field) -> tuple[int, ...]:
    if not isinstance(v, (list, tuple)) or not all(isinstance(i, int) and 0 <= i < dim for i in v):
        raise InputError(source, field, f"expected a list of state indices in [0, {dim}), got {v!r}")
    return tuple(v)


def _pairs(v, dim, source, field) -> tuple[tuple[int, int], ...]:
    ok = isinstance(v, (list, tuple)) and all(
        isinstance(p, (list, tuple)) and len(p) == 2 and all(isinstance(i, int) and 0 <= i < dim for i in p) for p in v)
    cols = [i for p in v for i in p] if ok else []
    if not ok or len(set(cols)) != len(cols):
        raise InputError(source, field, f"expected a list of [cos_index, sin_index] pairs of distinct state indices "
                                        f"in [0, {dim}), got {v!r}")
    return tuple((int(c), int(s)) for c, s in v)


def define_system(name: str, f: Callable, *, state_box, control_box, x_ref, u_ref=None, initial_box=None,
                  dt: float = 0.1, horizon: int = 100, discrete: bool = False, state_names=(), control_names=(),
                  angle_indices=(), position_indices=(), cost_weights=(), substeps: int = 1,
                  warm_start: Callable | None = None,
                  parameter_shifts: dict[str, Callable] | None = None) -> CustomSystem:
    """A system from a JAX function ``f(x, u)``, checked (shape, finiteness, differentiability).

    Boxes are ``(low, high)`` pairs or :class:`Box`; ``initial_box`` defaults to the middle half of X,
    ``u_ref`` to the centre of U. ``cost_weights`` weight each state in the data generator's iLQR cost;
    ``warm_start(x) -> u``, a crude stabilising feedback, seeds its iLQR (default: u_ref), which an
    open-loop unstable system needs. ``parameter_shifts`` names other functions ``f`` (the robot
    with a heavier payload, say) for the robustness scenarios: ``{"payload+1kg": f_heavy}``.
    """
    as_box = lambda b: b if isinstance(b, Box) else Box(*b)  # noqa: E731
    X, U = as_box(state_box), as_box(control_box)
    X0 = as_box(initial_box) if initial_box is not None else _middle_half(X)
    system = CustomSystem(
        fn=f, state_box=X, control_box=U, initial_box=X0,
        x_ref=_vector(x_ref, X.dim, name, "x_ref"),
        u_ref=_vector(U.center if u_ref is None else u_ref, U.dim, name, "u_ref"),
        dt=float(dt), horizon=int(horizon), discrete=bool(discrete), name=str(name),
        state_names=tuple(state_names), control_names=tuple(control_names),
        angle_indices=_indices(list(angle_indices), X.dim, name, "angle_indices"),
        position_indices=_indices(list(position_indices), X.dim, name, "position_indices"),
        cost_weights=tuple(float(w) for w in cost_weights), substeps=int(substeps), warm_start=warm_start,
        parameter_shifts=tuple((str(k), (("fn", fn),)) for k, fn in (parameter_shifts or {}).items()))
    check_system(system, source=name)
    for shift, _ in system.parameter_shifts:
        check_system(system.shifted(shift), source=f"{name} (parameter shift {shift!r})")
    return system


def check_system(system: AbstractSystem, source: str = "system") -> None:
    """Raise :class:`SystemSpecError` unless ``system.step`` maps (n,), (m,) to a finite, differentiable (n,)."""
    if not isinstance(system, AbstractSystem):
        raise SystemSpecError(f"{source}: expected a contractlearn AbstractSystem, got {type(system).__name__}")
    n, m = system.n, system.m
    if np.shape(system.x_ref) != (n,) or np.shape(system.u_ref) != (m,):
        raise SystemSpecError(f"{source}: x_ref must have shape ({n},) and u_ref ({m},); got "
                           f"{np.shape(system.x_ref)} and {np.shape(system.u_ref)}")
    if not getattr(system, "has_true_dynamics", True):
        return
    x, u = jnp.asarray(system.x_ref, jnp.float64), jnp.asarray(system.u_ref, jnp.float64)
    # a continuous f of the wrong shape would be broadcast by RK4, so it is checked before the step
    fn = system.step if getattr(system, "discrete", True) else system.vector_field
    untraceable = (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError,
                   jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError)
    hint = "write it with jax.numpy, not numpy, and without Python branches on values"
    try:
        out = jax.eval_shape(fn, x, u)
    except NoTrueDynamics:
        raise
    except untraceable as exc:
        raise SystemSpecError(f"{source}: f(x, u) cannot be traced by JAX, so it is not differentiable ({hint}): "
                              f"{type(exc).__name__}: {str(exc).splitlines()[0]}") from None
    except Exception as exc:  # whatever the user function raises, it is reported as theirs
        raise SystemSpecError(f"{source}: f(x, u) fails on x of shape ({n},) and u of shape ({m},): "
                              f"{type(exc).__name__}: {str(exc).splitlines()[0]}") from None
    if getattr(out, "shape", None) != (n,):
        raise SystemSpecError(f"{source}: f(x, u) must return shape ({n},), the state's; it returned "
                              f"{getattr(out, 'shape', type(out).__name__)}")
    try:
        jx, ju = jax.jacfwd(system.step, argnums=(0, 1))(x, u)
    except Exception as exc:
        raise SystemSpecError(f"{source}: f(x, u) is not differentiable by JAX ({hint}): "
                              f"{type(exc).__name__}: {str(exc).splitlines()[0]}") from None
    x_next = system.step(x, u)
    if not (np.all(np.isfinite(np.asarray(x_next))) and np.all(np.isfinite(np.asarray(jx)))
            and np.all(np.isfinite(np.asarray(ju)))):
        raise SystemSpecError(f"{source}: f(x_r, u_r) or its Jacobian is not finite")


def equilibrium_gap(system: AbstractSystem) -> float:
    """``||f_d(x_r, u_r) - x_r||``: zero when (x_r, u_r) is an equilibrium, as the method assumes."""
    return float(jnp.linalg.norm(system.step(system.x_ref, system.u_ref) - system.x_ref))


def portable_spec(spec: str | None) -> str | None:
    """A file spec ``robots.py:name`` made absolute, so that a run folder or data card names it from anywhere."""
    if spec and ".py:" in spec:
        path, _, attr = spec.rpartition(":")
        return f"{Path(path).resolve()}:{attr}"
    return spec


def load_system(spec: str) -> AbstractSystem:
    """Resolve a system spec (see the module docstring) into a checked system."""
    from . import BUILTIN_SYSTEMS

    if spec in BUILTIN_SYSTEMS:
        return BUILTIN_SYSTEMS[spec]()
    if spec.endswith(".json"):
        return DataSystem.from_card(read_card(spec), str(spec))
    if ":" not in spec:
        raise SystemSpecError(f"unknown system {spec!r}; expected one of {sorted(BUILTIN_SYSTEMS)}, an import path "
                           "'package.module:name', a file 'robots.py:name', or a system card 'card.json'")
    module_name, _, attr = spec.rpartition(":")
    try:
        if module_name.endswith(".py"):
            path = Path(module_name)
            if not path.exists():
                raise SystemSpecError(f"system {spec!r}: file {path} not found")
            mod_spec = importlib.util.spec_from_file_location(f"_contractlearn_user_{path.stem}", path)
            module = importlib.util.module_from_spec(mod_spec)
            sys.modules[mod_spec.name] = module
            mod_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except SystemSpecError:
        raise
    except Exception as exc:
        raise SystemSpecError(f"system {spec!r}: cannot import {module_name!r}: {type(exc).__name__}: {exc}") from None
    if not hasattr(module, attr):
        raise SystemSpecError(f"system {spec!r}: module {module_name!r} has no attribute {attr!r}")
    obj = getattr(module, attr)
    if not isinstance(obj, AbstractSystem) and callable(obj):
        try:
            obj = obj()
        except ContractLearnError:
            raise
        except Exception as exc:
            raise SystemSpecError(f"system {spec!r}: calling {attr}() failed: {type(exc).__name__}: {exc}") from None
    check_system(obj, source=spec)
    return obj
