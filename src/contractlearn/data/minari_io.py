"""Minari (HDF5) import and export of :class:`~contractlearn.data.Dataset`.

A Minari dataset is a folder ``ID/`` holding ``data/main_data.hdf5`` and ``data/metadata.json``.
One of our episodes becomes one Minari episode:

* ``observations [T+1, n]``: x_0 .. x_T (float64, exact);
* ``actions [T, m]``: u_0 .. u_{T-1};
* ``rewards [T]``: -||x_{t+1} - x_r|| when the system is known, else 0;
* ``terminations``: all false; ``truncations``: true at the last step, since our episodes end
  at the horizon T, not in a terminal state;
* ``infos["episode_id"] [T+1]``: our episode label, so that a round trip is exact.

The data-set card travels in the metadata under ``contractlearn_card`` (a JSON string).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .._io import _default
from ..errors import InputError, MissingExtra
from .dataset import FORMAT_VERSION, Dataset, validate_arrays

_ROOT_LOCK = threading.Lock()
CARD_KEY = "contractlearn_card"


def _minari():
    try:
        import minari  # noqa: F401
        import h5py  # noqa: F401
    except ImportError as exc:
        raise MissingExtra("minari", exc.name or "minari") from None
    return minari


def is_minari_path(path: str | os.PathLike) -> bool:
    """A folder holding ``data/main_data.hdf5`` (or that ``data`` folder, or the file itself)."""
    p = Path(path)
    return (p / "data" / "main_data.hdf5").exists() or (p / "main_data.hdf5").exists() or (
        p.suffix in (".hdf5", ".h5") and p.exists())


@contextlib.contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    # Minari's public writer places a dataset under $MINARI_DATASETS_PATH; point it at a private
    # temporary root for the duration, so that the export lands where the user asked.
    with _ROOT_LOCK:
        old = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = str(root)
        try:
            yield
        finally:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old


def export_minari(dataset: Dataset, out: str | os.PathLike, *, dataset_id: str | None = None,
                  system=None, overwrite: bool = False) -> Path:
    """Write ``dataset`` as a Minari dataset in the folder ``out`` (atomically: all or nothing)."""
    minari = _minari()
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise InputError(out, None, "exists and is not empty; choose a new folder or pass overwrite")
    name = dataset_id or f"{(dataset.system_name or 'custom')}-contractlearn-v0"
    if system is not None:
        obs_space = gym.spaces.Box(np.asarray(system.state_box.low), np.asarray(system.state_box.high), dtype=np.float64)
        act_space = gym.spaces.Box(np.asarray(system.control_box.low), np.asarray(system.control_box.high), dtype=np.float64)
        x_ref = np.asarray(system.x_ref)
    else:
        obs_space = gym.spaces.Box(-np.inf, np.inf, (dataset.n,), dtype=np.float64)
        act_space = gym.spaces.Box(-np.inf, np.inf, (dataset.m,), dtype=np.float64)
        x_ref = None
    buffers = []
    for k, (s, (x, u)) in enumerate(zip(dataset.episode_slices, dataset.episodes())):
        t = len(u)
        reward = -np.linalg.norm(x[1:] - x_ref, axis=1) if x_ref is not None else np.zeros(t)
        trunc = np.zeros(t, bool)
        trunc[-1] = True
        buffers.append(EpisodeBuffer(
            id=k, observations=x, actions=u, rewards=reward, terminations=np.zeros(t, bool), truncations=trunc,
            infos={"episode_id": np.full(t + 1, int(dataset.episode_ids[s.start]), dtype=np.int64)}))
    card = {"format_version": FORMAT_VERSION, "system": dataset.system_name, **dataset.info}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.minari."))
    try:
        with _datasets_root(tmp_root), warnings.catch_warnings():
            # Minari nags about optional provenance fields (author, permalink); the card carries ours.
            warnings.simplefilter("ignore", UserWarning)
            created = minari.create_dataset_from_buffers(
                name, buffers, observation_space=obs_space, action_space=act_space,
                algorithm_name=str(dataset.info.get("generator", "offline data")),
                description="Transitions exported by contractlearn; the data-set card is in contractlearn_card.")
            created.storage.update_metadata({CARD_KEY: json.dumps(card, default=_default)})
        staged = tmp_root / name
        if out.exists():
            shutil.rmtree(out)
        os.replace(staged, out)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return out


def load_minari(path: str | os.PathLike, *, system=None) -> Dataset:
    """Load a Minari dataset folder (or a locally installed dataset id) into a :class:`Dataset`."""
    minari = _minari()
    p = Path(path)
    if p.is_file():
        p = p.parent
    data_dir = p / "data" if (p / "data" / "main_data.hdf5").exists() else p
    try:
        if (data_dir / "main_data.hdf5").exists():
            md = minari.MinariDataset(data_dir)
        else:
            md = minari.load_dataset(str(path))
    except Exception as exc:  # h5py and minari raise many types (RuntimeError, OSError, KeyError...) on corrupt files
        raise InputError(path, None, f"not a readable Minari dataset ({type(exc).__name__}: {exc})") from None
    try:
        xs, us, ids = _read_episodes(md, path)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(path, None, f"not a readable Minari dataset ({type(exc).__name__}: {exc})") from None
    if not xs:
        raise InputError(path, "episodes", "the Minari dataset holds no transitions")
    arrays = {
        "states": np.concatenate([x[:-1] for x in xs]),
        "controls": np.concatenate(us),
        "next_states": np.concatenate([x[1:] for x in xs]),
        "episode_ids": np.concatenate([np.full(len(u), i, np.int64) for u, i in zip(us, ids)]),
    }
    data = validate_arrays(arrays, source=str(path), system=system)
    card: dict[str, Any] = {}
    raw = md.storage.metadata.get(CARD_KEY)
    if isinstance(raw, str):
        try:
            card = json.loads(raw)
        except json.JSONDecodeError:
            card = {}
    card.pop("format_version", None)
    name = card.pop("system", None)
    if not card:
        card["source"] = {"minari_id": md.spec.dataset_id}
    return Dataset(**data, system_name=name if isinstance(name, str) else None, info=card)


def _read_episodes(md, path):
    xs, us, ids = [], [], []
    for k, ep in enumerate(md.iterate_episodes()):
        obs, act = ep.observations, ep.actions
        if not isinstance(obs, np.ndarray) or not isinstance(act, np.ndarray):
            raise InputError(path, "observations", "expected Box observations and actions (flat arrays), "
                                                    f"got {type(obs).__name__} and {type(act).__name__}")
        if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act) + 1:
            raise InputError(path, f"episode_{ep.id}", f"expected observations [T+1, n] and actions [T, m], "
                                                      f"got {obs.shape} and {act.shape}")
        if len(act) == 0:
            continue
        label = ep.infos.get("episode_id") if isinstance(ep.infos, dict) else None
        label = int(np.asarray(label).reshape(-1)[0]) if label is not None and np.size(label) else k
        xs.append(obs)
        us.append(act)
        ids.append(label)
    return xs, us, ids
