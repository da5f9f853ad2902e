"""The offline-RL baselines through d3rlpy, trained on exactly the same offline episodes: CQL (Kumar
et al. 2020) and behaviour cloning (BC), the first baseline of any offline method: the data are
iLQR's, an expert's, so imitating them is the obvious alternative to learning a model.

* Reward (CQL) ``r_t = -||x_{t+1} - x_r||`` (SI units).
* Episode ends: our episodes stop at the horizon T, so the last step is a *timeout*, never a
  *terminal*; a terminal would tell CQL that the value after it is zero.
* Observations are min-max scaled with the state box X and actions with the control box U, so the
  networks see [-1, 1] and d3rlpy's tanh policy maps back into U.
* torch runs with one thread: on these 2-core machines more threads stall single steps for seconds.

Needs the ``cql`` extra (d3rlpy and torch). Nothing else in contractlearn imports torch.

No file here runs code when loaded. A model is its networks' weights (d3rlpy's ``save_model``, torch's
zip of tensors) beside a JSON header with the algorithm, the settings, the dimensions and the weights'
SHA-256; the algorithm is rebuilt from the header and the system's boxes, and the weights are read by
torch's weights-only loader, which refuses any other object (a pickle that would run code, say). The
hash guards against corruption, not against an edited folder: the loader is what keeps code out.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import io
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from .angles import difference
from ._io import file_sha256, read_json_object
from .checkpoint import read_hashed, write_hashed
from .config import Strategy
from .data import Dataset
from .errors import CheckpointError, MissingExtra

FORMAT_VERSION = 2  # 2: weights (.pt) instead of d3rlpy's pickled .d3; its "kind" names the algorithm


def require_extra() -> None:
    """Raise :class:`MissingExtra` naming the install command if d3rlpy or torch is missing."""
    _import()


def _import():
    try:
        # d3rlpy imports the retired ``gym``, which prints a migration notice on import; silence it
        with contextlib.redirect_stderr(io.StringIO()):
            import d3rlpy
        import torch
    except ImportError as exc:
        raise MissingExtra("cql", exc.name or "d3rlpy") from None
    torch.set_num_threads(1)
    _quiet_d3rlpy()
    return d3rlpy, torch


def _quiet_d3rlpy() -> None:
    # d3rlpy logs every model build and epoch through structlog, and warns on each resumed segment
    # ("skip building models"); keep errors only
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))


class OfflineRLConfig(Strategy):
    """Settings of :func:`train_offline`, one member per d3rlpy algorithm (``kind``: ``"cql"``, ``"bc"``).
    Each has ``steps``, ``batch_size``, ``hidden``, ``log_every``, ``checkpoint_every`` and ``seed``."""

    @abc.abstractmethod
    def algo_config(self, d3rlpy, scalers: dict[str, Any], encoder):
        """d3rlpy's config of the algorithm, with the box scalers and the networks' encoder."""


@dataclasses.dataclass(frozen=True)
class CQLConfig(OfflineRLConfig):
    """CQL's settings (d3rlpy's defaults unless stated)."""

    kind: ClassVar[str] = "cql"
    #: Gradient steps; the default finishes in well under 10 minutes here (docs/baselines.md).
    steps: int = 5000
    batch_size: int = 256
    gamma: float = 0.99
    actor_learning_rate: float = 1e-4
    critic_learning_rate: float = 3e-4
    conservative_weight: float = 5.0
    hidden: tuple[int, ...] = (256, 256)
    log_every: int = 500
    #: Steps per training segment, each ending in a checkpoint when a folder is given.
    checkpoint_every: int = 1000
    seed: int = 0

    def algo_config(self, d3rlpy, scalers, encoder):
        return d3rlpy.algos.CQLConfig(
            **scalers, batch_size=self.batch_size, gamma=self.gamma, actor_learning_rate=self.actor_learning_rate,
            critic_learning_rate=self.critic_learning_rate, conservative_weight=self.conservative_weight,
            actor_encoder_factory=encoder, critic_encoder_factory=encoder)


@dataclasses.dataclass(frozen=True)
class BCConfig(OfflineRLConfig):
    """Behaviour cloning's settings: a deterministic policy regressed on the data's (x, u) pairs (mean
    squared error), the same networks as CQL's actor, and the same number of steps by default."""

    kind: ClassVar[str] = "bc"
    steps: int = 5000
    batch_size: int = 256
    learning_rate: float = 1e-3
    hidden: tuple[int, ...] = (256, 256)
    log_every: int = 500
    checkpoint_every: int = 1000
    seed: int = 0

    def algo_config(self, d3rlpy, scalers, encoder):
        return d3rlpy.algos.BCConfig(**scalers, batch_size=self.batch_size, learning_rate=self.learning_rate,
                                     policy_type="deterministic", encoder_factory=encoder)


@dataclasses.dataclass(frozen=True)
class OfflineTrainingResult:
    algo: Any
    train_time_s: float
    steps: int
    steps_per_s: float


def to_mdp_dataset(data: Dataset, system):
    """d3rlpy's MDPDataset of ``data``: rewards -||x_{t+1} - x_r||, a timeout at each episode's end."""
    d3rlpy, _ = _import()
    x_ref = np.asarray(system.x_ref, np.float64)
    rewards = -np.linalg.norm(difference(data.next_states, x_ref, system.angle_indices), axis=1)
    ends = np.zeros(len(data), bool)
    for s in data.episode_slices:
        ends[s.stop - 1] = True
    return d3rlpy.dataset.MDPDataset(
        observations=data.states.astype(np.float32), actions=data.controls.astype(np.float32),
        rewards=rewards.astype(np.float32)[:, None], terminals=np.zeros(len(data), np.float32),
        timeouts=ends.astype(np.float32), action_space=d3rlpy.ActionSpace.CONTINUOUS)


def _algo_config(system, config: OfflineRLConfig):
    d3rlpy, _ = _import()
    scalers = {
        "observation_scaler": d3rlpy.preprocessing.MinMaxObservationScaler(
            minimum=np.asarray(system.state_box.low, np.float32), maximum=np.asarray(system.state_box.high, np.float32)),
        "action_scaler": d3rlpy.preprocessing.MinMaxActionScaler(
            minimum=np.asarray(system.control_box.low, np.float32),
            maximum=np.asarray(system.control_box.high, np.float32))}
    return config.algo_config(d3rlpy, scalers, d3rlpy.models.VectorEncoderFactory(hidden_units=list(config.hidden)))


def train_offline(data: Dataset, system, config: OfflineRLConfig = CQLConfig(), *,
                  progress: Callable[[int, int, dict[str, float]], None] | None = None,
                  checkpoint_dir: str | os.PathLike | None = None) -> OfflineTrainingResult:
    """Train ``config``'s algorithm (CQL or BC) on ``data``; ``progress(step, total, info)`` every
    ``config.log_every`` steps.

    Training runs in segments of ``config.checkpoint_every`` steps. With ``checkpoint_dir`` each
    segment ends in a checkpoint (``KIND_train.pt``, d3rlpy's networks and optimisers, and
    ``KIND_train.json``: step, the numpy and torch generator states, and the SHA-256 of the ``.pt``),
    and a rerun with the same config resumes from it, bit-identical to an uninterrupted run.
    """
    d3rlpy, torch = _import()
    d3rlpy.seed(config.seed)
    torch.manual_seed(config.seed)
    dataset = to_mdp_dataset(data, system)
    algo = _algo_config(system, config).create(device="cpu:0")
    ckpt = Path(checkpoint_dir) / f"{config.kind}_train" if checkpoint_dir is not None else None
    done, elapsed_before = 0, 0.0
    if ckpt is not None and ckpt.with_suffix(".json").exists():
        header = _read_train_header(ckpt)
        if header.get("config") == config.to_json() and header.get("kind") == f"{config.kind}_train":
            algo.build_with_dataset(dataset)
            if file_sha256(ckpt.with_suffix(".pt")) != header.get("sha256"):
                raise CheckpointError(ckpt.with_suffix(".pt"), "sha256", "does not match its header "
                                                                        "(delete it to start over)")
            _load_weights(algo, ckpt.with_suffix(".pt"), torch)
            np.random.set_state(("MT19937", np.asarray(header["numpy_state"][0], np.uint32), *header["numpy_state"][1:]))
            torch.set_rng_state(torch.tensor(header["torch_state"], dtype=torch.uint8))
            algo.set_grad_step(int(header["grad_step"]))  # d3rlpy keeps it outside the saved model
            done, elapsed_before = int(header["step"]), float(header["elapsed_s"])
    t0 = time.perf_counter()

    def callback(_algo, epoch, step):
        total = done + step
        if progress is not None and (total % config.log_every == 0 or total == config.steps):
            progress(total, config.steps, {"steps_per_s": (total) / max(elapsed_before + time.perf_counter() - t0, 1e-9)})

    while done < config.steps:
        n = min(config.checkpoint_every, config.steps - done)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            algo.fit(dataset, n_steps=n, n_steps_per_epoch=n, show_progress=False,
                     logger_adapter=d3rlpy.logging.NoopAdapterFactory(), callback=callback, save_interval=10**9)
        done += n
        if ckpt is not None:
            _save_train_checkpoint(ckpt, algo, config, done, elapsed_before + time.perf_counter() - t0, torch)
    elapsed = elapsed_before + time.perf_counter() - t0
    return OfflineTrainingResult(algo, elapsed, config.steps, config.steps / max(elapsed, 1e-9))


def _save_train_checkpoint(ckpt: Path, algo, config: OfflineRLConfig, step: int, elapsed: float, torch) -> None:
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    np_state = np.random.get_state()
    header = {"kind": f"{config.kind}_train", "format_version": FORMAT_VERSION, "config": config.to_json(), "step": step,
              "grad_step": int(algo.grad_step), "elapsed_s": elapsed,
              "numpy_state": [np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
              "torch_state": torch.get_rng_state().tolist()}
    write_hashed(ckpt.with_suffix(".pt"), ckpt.with_suffix(".json"), lambda tmp: algo.save_model(str(tmp)), header,
                 "sha256")


def _read_train_header(ckpt: Path) -> dict:
    """The header that matches ``KIND_train.pt`` (``.next.json`` after a kill between the two renames)."""
    header = read_hashed(ckpt.with_suffix(".pt"), ckpt.with_suffix(".json"), "sha256")
    if header is None:
        raise CheckpointError(ckpt.with_suffix(".pt"), "sha256", "no header matches this training checkpoint "
                                                               "(delete it to start over)")
    return header


def _load_weights(algo, path: Path, torch) -> None:
    """Fill ``algo``'s networks (and optimisers) from ``path`` through torch's weights-only loader."""
    import pickle

    try:
        states = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        raise CheckpointError(path, None, "not a file of weights (torch's weights-only loader refused it: "
                                          f"{str(exc).splitlines()[0]})") from None
    modules = algo.impl.modules.create_checkpointer("cpu:0").modules
    if not isinstance(states, dict) or set(states) != set(modules):
        raise CheckpointError(path, None, f"expected the weights of {sorted(modules)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, module in modules.items():
            module.load_state_dict(states[name])


def save_offline(path: str | os.PathLike, algo, system, config: OfflineRLConfig, extra: dict | None = None) -> Path:
    """Write ``path.pt`` (the weights) and ``path.json`` (algorithm, settings, dimensions and the weights'
    SHA-256)."""
    path = Path(path)
    header = {"format_version": FORMAT_VERSION, "kind": config.kind, "system": system.name, "n": system.n,
              "m": system.m, "config": config.to_json(), **(extra or {})}
    write_hashed(path.with_suffix(".pt"), path.with_suffix(".json"), lambda tmp: algo.save_model(str(tmp)), header,
                 "sha256")
    return path.with_suffix(".pt")


def load_offline(path: str | os.PathLike, system):
    """Rebuild a model saved by :func:`save_offline` for ``system``; nothing in its files is executed."""
    d3rlpy, torch = _import()
    path = Path(path)
    head_path, file_path = path.with_suffix(".json"), path.with_suffix(".pt")
    if not head_path.exists() or not file_path.exists():
        raise CheckpointError(file_path, None, "missing the .pt weights or their .json header")
    header = read_json_object(head_path, CheckpointError, "a JSON object (an offline-RL model's header)")
    kinds = sorted(OfflineRLConfig._members)
    if header.get("kind") not in kinds or header.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(head_path, "kind", f"expected the header of one of {kinds}, format version "
                                                 f"{FORMAT_VERSION}")
    for name, want in (("n", system.n), ("m", system.m)):
        if header.get(name) != want:
            raise CheckpointError(head_path, name, f"the model has {name} = {header.get(name)}, the system {want}")
    if read_hashed(file_path, head_path, "sha256") is None:
        raise CheckpointError(file_path, "sha256", "does not match its header: the file is corrupt (changed or cut short)")
    config = OfflineRLConfig.from_json({**header.get("config", {}), "kind": header["kind"]},
                                       source=f"{head_path}: config")
    algo = _algo_config(system, config).create(device="cpu:0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        algo.create_impl((system.n,), system.m)
    _load_weights(algo, file_path, torch)
    return algo


class OfflineController:
    """A d3rlpy model's deterministic policy as a batched controller (stepped from Python, not jitted)."""

    def __init__(self, algo, system):
        self.algo = algo
        self.low = np.asarray(system.control_box.low)
        self.high = np.asarray(system.control_box.high)

    def reset(self, x0s):
        return None

    def act(self, state, xs):
        u = self.algo.predict(np.asarray(xs, np.float32))
        return np.clip(np.asarray(u, np.float64), self.low, self.high), state
