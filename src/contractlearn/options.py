"""Options and helpers that several commands share: the data set's options, L_tr's form, name lists."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, get_args

import typer
from rich.markup import escape

from .console import choices, console, system_option
from .methods import Tracking as TrackingForm

ACCEPT_REFERENCE = typer.Option(False, "--accept-reference", help="with --data and no system card: run on the "
                                "inferred reference even where its check against the data fails")

MIN_KEPT = typer.Option(0.5, min=0.0, max=1.0, help="iLQR data: stop with an error when fewer than this fraction "
                        "of the episodes asked for stay inside X (0: keep whatever stayed)")


# typer's choice of L_tr's forms, from the one definition (methods.Tracking)
Tracking = choices("Tracking", *get_args(TrackingForm))
DataFormat = choices("DataFormat", "minari", "npz")
Executor = choices("Executor", "local", "ray")


TRACKING = typer.Option(None, help="what the contraction policies' L_tr measures of each k-step rollout: "
                        "final (its last error, the paper's) or mean (its mean error: steadier training; see "
                        "docs/results.md, real-robot data). Default: final on the paper's systems (car, drone, "
                        "pendulum), mean on any other")


def load_dataset(data: Path, system: Optional[str], *, required: bool = True, data_only: bool = False,
                 accept_reference: bool = False):
    """The data set and its system (:func:`contractlearn.data.resolve.open_dataset`), its notes printed."""
    from .data.resolve import open_dataset

    checked = open_dataset(data, system, system_option, required=required, data_only=data_only,
                           accept_reference=accept_reference)
    for note in checked.notes:
        console.print(f"[yellow]note:[/yellow] {escape(note)}")
    for warning in checked.warnings:
        console.print(f"[yellow]warning:[/yellow] {escape(warning)}")
    return checked.dataset, checked.system


def name_list(text: str, option: str, allowed, other: tuple[str, tuple] | None = None,
              none_ok: bool = True) -> tuple[str, ...]:
    """A comma-separated list of names among ``allowed``; ``none`` or nothing is the empty list where
    ``none_ok``. A name that belongs in the ``other`` option says so. Method names take a hyphen for an
    underscore (``no-contraction``), as :func:`contractlearn.methods.from_cli` does."""
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if other is not None:
        names = tuple(n.replace("-", "_") for n in names)
    expected = f"expected names among {', '.join(allowed)}" + (", or none" if none_ok else "")
    if none_ok and names in ((), ("none",)):
        return ()
    for name in names or ("",):
        if other is not None and name in other[1]:
            raise typer.BadParameter(f"{name} goes in {other[0]}, not here; {expected}", param_hint=option)
        if name not in allowed:
            raise typer.BadParameter(f"unknown name {name!r}; {expected}", param_hint=option)
    return names
