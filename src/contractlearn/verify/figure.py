"""The verification figure: 2-D slices through x_r, each box coloured by its verdict."""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from .._io import atomic_path  # noqa: E402
from .branch import FALSIFIED, UNDECIDED, VERIFIED, Partition  # noqa: E402

COLOURS = {VERIFIED: "#2ca02c", UNDECIDED: "#bbbbbb", FALSIFIED: "#d62728"}
NAMES = {VERIFIED: "verified", UNDECIDED: "undecided", FALSIFIED: "falsified"}


def slice_pairs(n: int) -> list[tuple[int, int]]:
    """Consecutive coordinate pairs: (0, 1), (2, 3), ... (at most four panels)."""
    return [(i, i + 1) for i in range(0, n - 1, 2)][:4]


def plot_slices(part: Partition, z_ref, scaling, state_names, path: str | Path, title: str) -> Path:
    """Boxes that hold x_r in every other coordinate, drawn in the system's units, written to ``path``."""
    fig = slices_figure(part, z_ref, scaling, state_names, title)
    path = Path(path)
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def slices_figure(part: Partition, z_ref, scaling, state_names, title: str):
    """The figure of :func:`plot_slices`, its title wrapped to fit its width."""
    z_ref = np.asarray(z_ref, float)
    center, half = np.asarray(scaling.center, float), np.asarray(scaling.half_width, float)
    leaves = part.leaves
    pairs = slice_pairs(len(z_ref))
    fig, axes = plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 3.8), squeeze=False)
    for ax, (i, j) in zip(axes[0], pairs):
        others = [k for k in range(len(z_ref)) if k not in (i, j)]
        hit = leaves[np.all((part.lo[leaves][:, others] <= z_ref[others]) & (part.hi[leaves][:, others] >= z_ref[others]),
                            axis=1)] if others else leaves
        for node in hit:
            lo = center + half * part.lo[node]
            hi = center + half * part.hi[node]
            ax.add_patch(Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], facecolor=COLOURS[part.verdict[node]],
                                   edgecolor="white", linewidth=0.2))
        x_ref = center + half * z_ref
        ax.plot([x_ref[i]], [x_ref[j]], "k*", markersize=9, label="x_r")
        lo0, hi0 = center + half * part.lo[0], center + half * part.hi[0]
        ax.set_xlim(lo0[i], hi0[i])
        ax.set_ylim(lo0[j], hi0[j])
        ax.set_xlabel(state_names[i])
        ax.set_ylabel(state_names[j])
    handles = [Rectangle((0, 0), 1, 1, color=COLOURS[v]) for v in NAMES]
    fig.legend(handles, list(NAMES.values()), loc="lower center", ncol=3, fontsize=8, frameon=False)
    # wrapped to the figure's width: a one-panel figure (the car's three states) is 4.2 inches wide, and
    # a 10-point character some 0.08 inch
    width_in = fig.get_size_inches()[0]
    wrapped = textwrap.fill(title, width=max(20, int(width_in * 11)))
    lines = wrapped.count("\n") + 1
    fig.suptitle(wrapped, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1 - 0.07 * lines))
    return fig
