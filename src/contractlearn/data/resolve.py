"""Which system a data set belongs to, and whether it fits that system's boxes."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

from .dataset import Dataset, check_dimensions


@dataclasses.dataclass(frozen=True)
class CheckedDataset:
    """A data set, its system (``None`` where none was asked for or named), and what a user should be
    told about them (an inferred system, states outside the boxes)."""

    dataset: Dataset
    system: object | None
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


def system_for_data(ds: Dataset, spec: str | None, data: Path, make_system: Callable, *,
                    data_only: bool = False) -> tuple[object, tuple[str, ...]]:
    """The system of a data set: ``spec``, else the one its card names, else a card it carries, else
    boxes and reference inferred from the data (dataset-only mode). Returns it and any note."""
    from ..systems import DataSystem

    notes: tuple[str, ...] = ()
    if spec:
        system = make_system(spec)
    elif ds.system_name and not data_only:
        system = make_system(ds.system_name)
    elif isinstance(ds.info.get("system_card"), dict):
        system = DataSystem.from_card(ds.info["system_card"], f"{data}: system_card")
    else:
        system = DataSystem.infer(ds, name=Path(data).stem if Path(data).suffix else Path(data).name,
                                  **({"dt": ds.info["dt"]} if isinstance(ds.info.get("dt"), float) else {}))
        notes = (f"{data}: no system given; boxes and reference inferred from the data (x_r = mean final state). "
                 "Pass --system card.json to set them.",)
    if data_only and system.has_true_dynamics:
        system = DataSystem.from_card(system.describe(), "system card")
    return system, notes


def open_dataset(data: Path, spec: str | None, make_system: Callable, *, required: bool = True,
                 data_only: bool = False) -> CheckedDataset:
    """Load and validate a data set against its system, and report states and inputs outside the boxes.

    ``make_system(spec)`` builds a named system (the CLI passes one that turns errors into its own).
    With ``required=False`` a data set that names no system comes back without one.
    """
    ds = Dataset.load(data)  # loaded once; the system, named by the card or the spec, is checked after
    if not required and not spec and not ds.system_name:
        return CheckedDataset(ds, None)
    system, notes = system_for_data(ds, spec, data, make_system, data_only=data_only)
    check_dimensions(ds.states, ds.controls, system, str(data))
    warnings = tuple(
        f"{data}: {entry['outside']} of {entry['total']} {label} lie outside the {system.name} box "
        f"(worst excess {entry['worst_excess']:.3g} at row {entry['worst_index']})"
        for label, entry in ds.box_report(system).items() if entry["outside"])
    return CheckedDataset(ds, system, notes, warnings)
