"""Offline data sets D of transitions (x_t, u_t, x_{t+1}) with episode boundaries.

On disk a data set is ``dataset.npz`` (plain numeric arrays, never pickled objects) with the fields

==============  ===========  ======================================================
field           shape        meaning
==============  ===========  ======================================================
states          [N, n]       x_t
controls        [N, m]       u_t
next_states     [N, n]       x_{t+1}
episode_ids     [N]          integer episode label; each episode is one contiguous block,
                             in time order, with ``next_states[i] == states[i + 1]``
==============  ===========  ======================================================

and, beside it, ``dataset.json``: the data-set card (system, boxes, seed, generator settings,
the fraction of episodes that reached the reference).
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .._io import read_json_object, write_json, write_npz
from ..errors import InputError

FIELDS = ("states", "controls", "next_states", "episode_ids")
FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """Transitions of one system, flat over episodes (see the module docstring for the layout)."""

    states: np.ndarray
    controls: np.ndarray
    next_states: np.ndarray
    episode_ids: np.ndarray
    system_name: str | None = None
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def from_episodes(cls, states, controls, *, system_name=None, info=None) -> "Dataset":
        """From episode arrays ``states [E, T+1, n]`` and ``controls [E, T, m]`` (or lists of them)."""
        xs, us, xn, ids = [], [], [], []
        for e, (x, u) in enumerate(zip(states, controls)):
            x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
            xs.append(x[:-1])
            xn.append(x[1:])
            us.append(u)
            ids.append(np.full(len(u), e, dtype=np.int64))
        return cls(
            np.concatenate(xs), np.concatenate(us), np.concatenate(xn), np.concatenate(ids),
            system_name=system_name, info=dict(info or {}),
        )

    # --- views --------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.states.shape[1])

    @property
    def m(self) -> int:
        return int(self.controls.shape[1])

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def episode_slices(self) -> list[slice]:
        ids = self.episode_ids
        cut = np.flatnonzero(np.diff(ids) != 0) + 1
        bounds = np.concatenate([[0], cut, [len(ids)]])
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    @property
    def num_episodes(self) -> int:
        return len(self.episode_slices)

    def episodes(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(states [T+1, n], controls [T, m])`` for each episode."""
        for s in self.episode_slices:
            yield np.concatenate([self.states[s], self.next_states[s][-1:]]), self.controls[s]

    def select_episodes(self, indices) -> "Dataset":
        """The sub-data-set of the given episode positions (0-based, in file order)."""
        slices = self.episode_slices
        idx = np.concatenate([np.arange(slices[i].start, slices[i].stop) for i in indices]) if len(indices) else np.zeros(0, int)
        info = self.info
        if "episode_origin" in info:  # a bootstrap's: its episodes' original positions follow them
            info = {**info, "episode_origin": [info["episode_origin"][i] for i in indices]}
        return dataclasses.replace(
            self, states=self.states[idx], controls=self.controls[idx],
            next_states=self.next_states[idx], episode_ids=self.episode_ids[idx], info=info,
        )

    def bootstrap_episodes(self, seed: int) -> "Dataset":
        """A bootstrap of the episodes: as many as there are, drawn with replacement (seed ``seed``). Its
        ``info["episode_origin"]`` names each episode's original position, so that :meth:`split` keeps
        the copies of one episode in one part (none is trained on and held out at once)."""
        origin = np.asarray(self.info.get("episode_origin", np.arange(self.num_episodes)))
        picked = np.sort(np.random.default_rng([seed, 0xB007]).integers(0, self.num_episodes, self.num_episodes))
        out = self.select_episodes(picked)
        # select_episodes keeps the ids, so that copies share one; number them apart again
        ids = np.repeat(np.arange(len(picked)), [s.stop - s.start for s in (self.episode_slices[i] for i in picked)])
        return dataclasses.replace(out, episode_ids=ids, info={**self.info, "episode_origin": origin[picked].tolist(),
                                                              "bootstrap_seed": int(seed)})

    def split(self, fractions=(0.7, 0.15, 0.15), seed: int = 0) -> tuple["Dataset", "Dataset", "Dataset"]:
        """Split by episode (never by transition) into train, validation and test sets; the copies of one
        episode in a bootstrap (:meth:`bootstrap_episodes`) fall in one part."""
        origin = np.asarray(self.info.get("episode_origin", np.arange(self.num_episodes)))
        groups, group_of = np.unique(origin, return_inverse=True)
        e = len(groups)
        if e < 3:
            raise InputError("dataset", "episode_ids", f"need at least 3 episodes to split, got {e}")
        order = np.random.default_rng(seed).permutation(e)
        n_val = max(1, int(round(fractions[1] * e)))
        n_test = max(1, int(round(fractions[2] * e)))
        n_train = e - n_val - n_test
        parts = (order[:n_train], order[n_train : n_train + n_val], order[n_train + n_val :])
        return tuple(self.select_episodes(np.flatnonzero(np.isin(group_of, part))) for part in parts)  # type: ignore[return-value]

    # --- checks -------------------------------------------------------------------------------
    def box_report(self, system) -> dict[str, Any]:
        """Count states outside X and inputs outside U, with the worst offender of each."""
        out = {}
        for label, arr, box in (("states", self.states, system.state_box), ("controls", self.controls, system.control_box)):
            low, high = np.asarray(box.low), np.asarray(box.high)
            excess = np.maximum(low - arr, arr - high).max(axis=1)
            bad = excess > 1e-9
            entry = {"outside": int(bad.sum()), "total": int(len(arr))}
            if bad.any():
                i = int(np.argmax(excess))
                entry.update(worst_index=i, worst_value=arr[i].tolist(), worst_excess=float(excess[i]))
            out[label] = entry
        return out

    # --- I/O ----------------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``directory/dataset.npz`` and ``directory/dataset.json`` atomically."""
        directory = Path(directory)
        write_npz(directory / "dataset.npz", **{k: getattr(self, k) for k in FIELDS})
        card = {"format_version": FORMAT_VERSION, "system": self.system_name, "transitions": len(self),
                "episodes": self.num_episodes, **self.info}
        write_json(directory / "dataset.json", card)
        return directory / "dataset.npz"

    def to_csv(self, path: str | os.PathLike, system=None) -> Path:
        """Write the trajectory CSV of :mod:`contractlearn.data.csv_io`."""
        from .csv_io import save_csv

        return save_csv(self, path, getattr(system, "state_names", ()), getattr(system, "control_names", ()),
                        dt=getattr(system, "dt", None))

    def to_minari(self, out: str | os.PathLike, *, dataset_id: str | None = None, system=None,
                  overwrite: bool = False) -> Path:
        """Export as a Minari (HDF5) dataset folder; needs the ``minari`` extra."""
        from .minari_io import export_minari

        return export_minari(self, out, dataset_id=dataset_id, system=system, overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike, *, system=None) -> "Dataset":
        """Load and validate ``dataset.npz`` (a directory holding one is accepted too), a trajectory CSV
        (see :mod:`contractlearn.data.csv_io`), or a Minari dataset folder (see
        :mod:`contractlearn.data.minari_io`).

        Raises :class:`InputError` naming the file, the field and the problem.
        """
        from .minari_io import is_minari_path, load_minari

        path = Path(path)
        if path.suffix.lower() == ".csv":
            from .csv_io import load_csv

            return load_csv(path, system=system)
        if is_minari_path(path):
            return load_minari(path, system=system)
        if path.is_dir():
            path = path / "dataset.npz"
        if not path.exists():
            raise InputError(path, None, "file not found")
        try:
            with np.load(path, allow_pickle=False) as f:
                names = set(f.files)
                arrays = {}
                for k in FIELDS:
                    if k not in names:
                        raise InputError(path, k, f"missing; a dataset needs the fields {list(FIELDS)}")
                    try:
                        arrays[k] = f[k]
                    except ValueError:
                        raise InputError(path, k, "holds Python objects (pickled data is never loaded); "
                                                  "expected a numeric array") from None
        except InputError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            raise InputError(path, None, f"not a readable .npz archive ({exc})") from None
        card: dict[str, Any] = {}
        card_path = path.with_suffix(".json")
        if card_path.exists():
            card = read_json_object(card_path, what="a JSON object (the data-set card)")
        data = validate_arrays(arrays, source=str(path), system=system)
        system_name = card.pop("system", None) if isinstance(card.get("system", None), str) else None
        card.pop("format_version", None)
        return cls(**data, system_name=system_name, info=card)


def validate_arrays(arrays: dict[str, Any], *, source: str, system=None) -> dict[str, np.ndarray]:
    """Check shapes, dtypes, finiteness, episode structure and agreement with ``system``."""
    out = {}
    for k in FIELDS:
        a = np.asarray(arrays[k])
        if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            raise InputError(source, k, f"expected a numeric array, got dtype {a.dtype}")
        out[k] = a
    for k in ("states", "controls", "next_states"):
        if out[k].ndim != 2:
            raise InputError(source, k, f"expected a 2-D array [N, dim], got shape {out[k].shape}")
        if np.issubdtype(out[k].dtype, np.complexfloating):
            raise InputError(source, k, "expected real numbers, got complex")
        out[k] = out[k].astype(np.float64)
    ids = out["episode_ids"]
    if ids.ndim != 1:
        raise InputError(source, "episode_ids", f"expected a 1-D array [N], got shape {ids.shape}")
    if not np.issubdtype(ids.dtype, np.integer):
        raise InputError(source, "episode_ids", f"expected integers, got dtype {ids.dtype}")
    n_rows = out["states"].shape[0]
    if n_rows == 0:
        raise InputError(source, "states", "the dataset is empty (0 transitions)")
    for k in ("controls", "next_states", "episode_ids"):
        if out[k].shape[0] != n_rows:
            raise InputError(source, k, f"has {out[k].shape[0]} rows but states has {n_rows}")
    if out["next_states"].shape[1] != out["states"].shape[1]:
        raise InputError(source, "next_states", f"has dimension {out['next_states'].shape[1]} "
                                                f"but states has {out['states'].shape[1]}")
    for k in ("states", "controls", "next_states"):
        bad = ~np.isfinite(out[k])
        if bad.any():
            row, col = map(int, np.argwhere(bad)[0])
            raise InputError(source, k, f"{int(bad.sum())} non-finite values (NaN or inf), first at row {row}, column {col}")
    ids = ids.astype(np.int64)
    change = np.flatnonzero(np.diff(ids) != 0) + 1
    block_ids = ids[np.concatenate([[0], change])]
    if len(np.unique(block_ids)) != len(block_ids):
        dup = next(i for i in block_ids if (block_ids == i).sum() > 1)
        raise InputError(source, "episode_ids", f"episode {int(dup)} is split into several blocks; "
                                                "each episode must be one contiguous block in time order")
    same = np.diff(ids) == 0
    gap = np.abs(out["next_states"][:-1] - out["states"][1:]).max(axis=1) if n_rows > 1 else np.zeros(0)
    scale = 1e-9 * (1.0 + np.abs(out["states"][1:]).max(axis=1)) if n_rows > 1 else np.zeros(0)
    broken = same & (gap > scale)
    if broken.any():
        i = int(np.flatnonzero(broken)[0])
        raise InputError(source, "next_states", f"row {i} does not continue into row {i + 1} of the same episode "
                                                f"{int(ids[i])} (next_states[{i}] != states[{i + 1}])")
    out["episode_ids"] = ids
    if system is not None:
        check_dimensions(out["states"], out["controls"], system, source)
    return out


def check_dimensions(states: np.ndarray, controls: np.ndarray, system, source: str) -> None:
    """Raise :class:`InputError` unless the state and control dimensions are ``system``'s."""
    if states.shape[1] != system.n:
        raise InputError(source, "states", f"has dimension {states.shape[1]}; system {system.name!r} has n = {system.n}")
    if controls.shape[1] != system.m:
        raise InputError(source, "controls", f"has dimension {controls.shape[1]}; system {system.name!r} has m = {system.m}")
