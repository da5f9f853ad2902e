"""The study's figures (paper Section 6.3): error over time, converged against initial error, RMSE against
model quality, the pendulum's trajectories and the robustness panel. :mod:`.report` links them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._io import atomic_path  # noqa: E402
from .evaluation import Criterion  # noqa: E402
from .methods import label  # noqa: E402
from .results import FamilyRow, MethodResult, Robustness  # noqa: E402


def _save(fig, path: Path) -> str:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    return path.name


def system_figures(folder: Path, system, curves: dict[str, Any], family_rows: list[FamilyRow],
                   traces: dict[str, np.ndarray] | None, criterion: Criterion = Criterion(), *,
                   robustness: Robustness | None = None, nominal: dict[str, MethodResult] | None = None) -> list[str]:
    """Draw the system's figures into ``folder``; return their file names. ``traces`` (``"true"`` and
    ``"learned"`` states of two starts) feed the figure of ``system.trace_groups``; ``robustness`` and
    the ``nominal`` results, the stabilised fractions under each scenario."""
    folder = Path(folder)
    names = []
    t = np.arange(system.horizon + 1) * system.dt
    fig, axes = plt.subplots(1, 2 if system.position_indices else 1, figsize=(11 if system.position_indices else 6, 4), squeeze=False)
    for ax, key, title in zip(axes[0], ("error", "position_error"), ("full-state error ||x - x_r|| (SI units, mixed)", "position error ||p - p_r|| (m)")):
        for method, c in curves.items():
            e = c[key]
            if e is None:
                continue
            # mean and std of log10(error): on a log axis an arithmetic mean - std is often negative,
            # and the band would fall off the plot
            log_e = np.log10(np.maximum(np.where(np.isfinite(e), e, np.nan), 1e-12))
            mean, std = np.nanmean(log_e, 0), np.nanstd(log_e, 0)
            ax.plot(t, 10**mean, label=label(method))
            ax.fill_between(t, 10 ** (mean - std), 10 ** (mean + std), alpha=0.2)
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(title)
        where = "" if system.has_true_dynamics else " (on the learned model)"
        ax.set_title(f"{system.name}: error over starts{where}, mean ± std of log10")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    names.append(_save(fig, folder / f"{system.name}_error_vs_time.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    for method, c in curves.items():
        ax.scatter(c["initial"], np.where(np.isfinite(c["converged"]), c["converged"], np.nan), s=8, alpha=0.6, label=label(method))
    first = next(iter(curves.values()))["initial"]
    span = np.array([np.nanmin(first), np.nanmax(first)])
    ax.plot(span, criterion.ratio * span, "k--", lw=0.8,
            label=f"stabilised below this line ({criterion.ratio:.0%} of initial)")
    ax.set_yscale("log")
    ax.set_xlabel("initial error ||x_0 - x_r|| (SI units, mixed)")
    ax.set_ylabel("converged error (mean of last 10 steps)")
    ax.set_title(f"{system.name}: converged against initial error"
                 + ("" if system.has_true_dynamics else " (on the learned model)"))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    names.append(_save(fig, folder / f"{system.name}_converged_vs_initial.png"))

    if family_rows:
        fig, ax = plt.subplots(figsize=(6, 4))
        mse = [r.test_mse for r in family_rows]
        for method in family_rows[0].methods:
            rm = [r.methods[method].rmse_mean for r in family_rows]
            sd = [r.methods[method].rmse_std for r in family_rows]
            ok = [r.methods[method].stabilizing for r in family_rows]
            # the lower bar is capped so that it stays on the log axis (a failed controller's RMSE is
            # tens of times a stabilising one's, which a linear axis flattens to a line at zero)
            low = np.minimum(sd, 0.9 * np.asarray(rm))
            line = ax.errorbar(mse, rm, yerr=[low, sd], marker="o", capsize=3, label=label(method))
            # N/A models get an open marker: text labels of several methods piled up at one model
            bad = [i for i, good in enumerate(ok) if not good]
            ax.scatter([mse[i] for i in bad], [rm[i] for i in bad], s=36, zorder=3, facecolors="white",
                       edgecolors=line[0].get_color(), linewidths=1.5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("model one-step test MSE")
        ax.set_ylabel("tracking-error RMSE (mean ± std over starts)")
        ax.scatter([], [], s=36, facecolors="white", edgecolors="grey", linewidths=1.5,
                   label=f"open marker: N/A (< {criterion.min_fraction:.0%} stabilised)")
        ax.margins(x=0.08)
        ax.set_title(f"{system.name}: RMSE against model quality")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        names.append(_save(fig, folder / f"{system.name}_rmse_vs_model_error.png"))

    if traces is not None and system.trace_groups:
        groups = system.trace_groups
        fig, axes = plt.subplots(len(groups), 2, figsize=(11, 3 * len(groups)), sharex=True, squeeze=False)
        for j in range(2):
            for row, (axis_label, indices) in enumerate(groups):
                ax = axes[row][j]
                for kind, style in (("learned", "--"), ("true", "-")):
                    xs = traces[kind][j]
                    for d, i in enumerate(indices):
                        # one colour per state, the line style for the model: learned and true side by side
                        ax.plot(t, xs[:, i], style, color=f"C{d}",
                                label=f"{system.state_names[i] if i < len(system.state_names) else f'x{i}'}, "
                                      f"{'learned model' if kind == 'learned' else 'true dynamics'}")
                if row == 0:
                    for d, i in enumerate(indices):
                        ax.axhline(float(system.x_ref[i]), color="grey", lw=0.8, ls=":",
                                   label="reference x_r" if d == 0 else None)
                ax.set_ylabel(axis_label)
                ax.grid(True, alpha=0.3)
                if row == len(groups) - 1:
                    ax.set_xlabel("time (s)")
                ax.set_title(f"start {j + 1}")
                ax.legend(fontsize=7)
        fig.suptitle(f"{system.name} under the contraction policy: learned model (dashed) vs true dynamics (solid)")
        names.append(_save(fig, folder / f"{system.name}_trajectories.png"))
    if robustness is not None and robustness.results:
        names.append(_robustness_figure(folder, system.name, robustness, nominal or {}))
    return names


def _robustness_figure(folder: Path, name: str, robustness: Robustness, nominal: dict[str, MethodResult]) -> str:
    rows = {"nominal": nominal, **robustness.results}
    methods = [m for m in nominal if all(m in r for r in robustness.results.values())]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(rows))
    for j, m in enumerate(methods):
        stab = [rows[s][m].stabilized_fraction for s in rows]
        conv = [rows[s][m].converged_error_median for s in rows]
        axes[0].bar(x + j * width, stab, width, label=label(m))
        axes[1].bar(x + j * width, conv, width, label=label(m))
    for ax in axes:
        ax.set_xticks(x + 0.4 - width / 2, list(rows), rotation=30, ha="right", fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("stabilised fraction of starts")
    axes[0].set_ylim(0, 1)
    axes[1].set_ylabel("median converged error ||x - x_r||")
    axes[1].set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{name}: every method under each perturbation scenario (true dynamics)")
    return _save(fig, folder / f"{name}_robustness.png")
