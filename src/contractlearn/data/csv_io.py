"""CSV import and export of trajectories: one row per time step, one block of rows per episode.

Columns (a header row is required; other columns are ignored):

===================  ============================================================================
column               meaning
===================  ============================================================================
``episode``          episode label (integer); each episode is one contiguous block of rows
``t``                optional time (or step) of the row; must increase within an episode
``x_<name>``, ``x<k>``  the state x_t, one column per state, in the order the columns appear
``u_<name>``, ``u<k>``  the input u_t applied from this row to the next; empty in an episode's last row
===================  ============================================================================

Row ``t`` and row ``t + 1`` of the same episode form the transition ``(x_t, u_t, x_{t+1})``; the input on
an episode's last row is not used and may be left empty.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path

import numpy as np

from .._io import atomic_path
from ..errors import InputError
from .dataset import Dataset, validate_arrays

_STATE = re.compile(r"^x(_.+|\d+)$")
_CONTROL = re.compile(r"^u(_.+|\d+)$")


def load_csv(path: str | os.PathLike, *, system=None) -> Dataset:
    """Read a trajectory CSV (see the module docstring); errors name the file, the row and the column."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, None, "file not found")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(path, None, f"not a readable CSV file ({exc})") from None
    if not rows:
        raise InputError(path, None, "empty file; expected a header row and one row per time step")
    header = [h.strip() for h in rows[0]]
    if "episode" not in header:
        raise InputError(path, "episode", f"missing column; the header has {header}")
    xs = [i for i, h in enumerate(header) if _STATE.match(h)]
    us = [i for i, h in enumerate(header) if _CONTROL.match(h)]
    if not xs:
        raise InputError(path, "x_*", "no state columns; name them x_<name> or x0, x1, ...")
    if not us:
        raise InputError(path, "u_*", "no input columns; name them u_<name> or u0, u1, ...")
    ep_col, t_col = header.index("episode"), (header.index("t") if "t" in header else None)
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    if len(body) < 2:
        raise InputError(path, None, "needs at least two rows of data (one transition)")

    def number(row_no, row, col, allow_empty=False):
        cell = row[col].strip() if col < len(row) else ""
        if cell == "" and allow_empty:
            return np.nan
        try:
            return float(cell)
        except ValueError:
            raise InputError(path, header[col], f"row {row_no}: expected a number, got {cell!r}") from None

    episodes, times, X, U = [], [], [], []
    for k, row in enumerate(body):
        row_no = k + 2  # 1-based, counting the header
        if len(row) < len(header):
            raise InputError(path, None, f"row {row_no}: has {len(row)} cells; the header has {len(header)}")
        ep = number(row_no, row, ep_col)
        if ep != int(ep):
            raise InputError(path, "episode", f"row {row_no}: expected an integer label, got {row[ep_col]!r}")
        episodes.append(int(ep))
        times.append(number(row_no, row, t_col) if t_col is not None else float(k))
        X.append([number(row_no, row, c) for c in xs])
        U.append([number(row_no, row, c, allow_empty=True) for c in us])
    episodes, times, X, U = np.asarray(episodes), np.asarray(times), np.asarray(X), np.asarray(U)

    last_of_episode = np.append(episodes[1:] != episodes[:-1], True)
    starts = np.flatnonzero(np.insert(last_of_episode[:-1], 0, True))
    seen: dict[int, int] = {}
    for i in starts:
        if int(episodes[i]) in seen:
            raise InputError(path, "episode", f"row {i + 2}: episode {episodes[i]} is split into several blocks (it "
                                              f"began at row {seen[int(episodes[i])] + 2}); each episode must be one "
                                              "contiguous block of rows in time order")
        seen[int(episodes[i])] = int(i)
    keep = ~last_of_episode
    for i in np.flatnonzero(keep):
        if not np.all(np.isfinite(U[i])):
            c = us[int(np.flatnonzero(~np.isfinite(U[i]))[0])]
            raise InputError(path, header[c], f"row {i + 2}: empty or non-finite input in the middle of episode "
                                              f"{episodes[i]} (only an episode's last row may leave it empty)")
        if times[i + 1] <= times[i]:
            raise InputError(path, "t", f"row {i + 3}: time {times[i + 1]} does not increase within episode {episodes[i]}")
    single = [int(e) for e in np.unique(episodes) if np.sum(episodes == e) < 2]
    if single:
        raise InputError(path, "episode", f"episode {single[0]} has one row; an episode needs at least two")
    arrays = {"states": X[keep], "controls": U[keep], "next_states": X[1:][keep[:-1]], "episode_ids": episodes[keep]}
    data = validate_arrays(arrays, source=str(path), system=system)
    info = {"source": {"format": "csv", "file": str(path), "state_columns": [header[c] for c in xs],
                       "control_columns": [header[c] for c in us]}}
    if t_col is not None:
        dts = np.diff(times)[keep[:-1]]
        info["dt"] = float(f"{np.median(dts):.12g}")  # the median of a float grid is off in the last digits
    return Dataset(**data, system_name=None, info=info)


def save_csv(dataset: Dataset, path: str | os.PathLike, state_names=(), control_names=(), dt: float | None = None) -> Path:
    """Write ``dataset`` in the CSV layout above, atomically."""
    path = Path(path)
    xn = [f"x_{s}" for s in state_names] if state_names else [f"x{i}" for i in range(dataset.n)]
    un = [f"u_{s}" for s in control_names] if control_names else [f"u{i}" for i in range(dataset.m)]
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "t", *xn, *un])
            labels = [dataset.episode_ids[sl.start] for sl in dataset.episode_slices]
            for e, (x, u) in zip(labels, dataset.episodes()):
                for t in range(len(x)):
                    time = t * dt if dt else t
                    w.writerow([int(e), repr(float(time)), *map(lambda v: repr(float(v)), x[t]),
                                *(map(lambda v: repr(float(v)), u[t]) if t < len(u) else [""] * dataset.m)])
    return path
