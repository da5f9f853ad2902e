"""Which system a data set belongs to, and whether it fits that system's boxes."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

from ..errors import InputError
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
                    data_only: bool = False, accept_reference: bool = False) -> tuple[object, tuple[str, ...]]:
    """The system of a data set: ``spec``, else the one its card names, else a card it carries, else
    boxes and reference inferred from the data (dataset-only mode). Returns it and any note.

    An inferred reference is checked against the data (:mod:`contractlearn.reference`); one that fails
    raises :class:`InputError` unless ``accept_reference``.
    """
    from ..reference import infer_reference
    from ..systems import DataSystem
    from ..systems.custom import data_fields

    notes: tuple[str, ...] = ()
    if spec and spec.endswith(".json"):
        from ..systems.custom import read_card

        system, notes = _carded(read_card(spec), spec, ds, data)
    elif spec:
        system = make_system(spec)
    elif ds.system_name and not data_only:
        system = make_system(ds.system_name)
    elif isinstance(ds.info.get("system_card"), dict):
        system, notes = _carded(ds.info["system_card"], f"{data}: system_card", ds, data)
    else:
        check = infer_reference(ds)
        verdict = "" if check.passed else " The check FAILED; the reference was accepted as asked."
        if not check.passed and not accept_reference:
            raise InputError(data, "x_ref", f"no system card, and the reference inferred from the data fails its "
                             f"check: {check.text()}. Give a system card (--system card.json) with the fields "
                             "state_box, control_box, x_ref and u_ref (initial_box, dt and angle_indices optional), "
                             "or pass --accept-reference to run on this x_r anyway")
        system = DataSystem.infer(ds, name=_data_name(data),
                                  x_ref=list(check.x_ref), u_ref=list(check.u_ref),
                                  reference_note=f"Reference inferred from the data: {check.text()}.{verdict}")
        derived = "; ".join(f"{k} {_shown(v)} from {why}" for k, (v, why) in data_fields(ds).items())
        notes = (f"{data}: no system given; boxes inferred from the data ranges, and {check.text()}.{verdict} "
                 f"From the data: {derived}. Pass --system card.json to set them (docs/byo.md, the system card).",)
    if data_only and system.has_true_dynamics:
        system = DataSystem.from_card(system.describe(), "system card")
    return system, notes


def _carded(card: dict, source: str, ds: Dataset, data: Path):
    """The system of a card, with the fields it leaves out taken from the data where the data determine
    them (dt, horizon, X0; the name from the data's file), and a note of where each field came from."""
    from ..systems import DataSystem
    from ..systems.custom import data_fields

    derived = {**data_fields(ds), "name": (_data_name(data), "the data's file name")}
    filled = {**card, **{k: v for k, (v, _) in derived.items() if k not in card}}
    from_card = [k for k in ("name", "dt", "horizon", "initial_box", "u_ref") if k in card]
    from_data = [f"{k} {_shown(v)} from {why}" for k, (v, why) in derived.items() if k not in card]
    defaults = [f"{k} {v}" for k, v in (("dt", 0.1), ("u_ref", "the centre of U")) if k not in filled]
    note = (f"{source}: state_box, control_box and x_ref from the card"
            + (f"; {', '.join(from_card)} from the card" if from_card else "")
            + (f"; from the data: {'; '.join(from_data)}" if from_data else "")
            + (f"; defaults: {', '.join(defaults)}" if defaults else "") + ".")
    return DataSystem.from_card(filled, source), (note,)


def _data_name(data: Path) -> str:
    return Path(data).stem if Path(data).suffix else Path(data).name


def _shown(value) -> str:
    if isinstance(value, dict):
        return "[" + ", ".join(f"{lo:.3g}..{hi:.3g}" for lo, hi in zip(value["low"], value["high"])) + "]"
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def open_dataset(data: Path, spec: str | None, make_system: Callable, *, required: bool = True,
                 data_only: bool = False, accept_reference: bool = False) -> CheckedDataset:
    """Load and validate a data set against its system, and report states and inputs outside the boxes.

    ``make_system(spec)`` builds a named system (the CLI passes one that turns errors into its own).
    With ``required=False`` a data set that names no system comes back without one. ``accept_reference``
    runs on an inferred reference that fails its check (:func:`system_for_data`).
    """
    ds = Dataset.load(data)  # loaded once; the system, named by the card or the spec, is checked after
    if not required and not spec and not ds.system_name:
        return CheckedDataset(ds, None)
    system, notes = system_for_data(ds, spec, data, make_system, data_only=data_only,
                                    accept_reference=accept_reference)
    check_dimensions(ds.states, ds.controls, system, str(data))
    if not system.has_true_dynamics:
        ds, system, notes = _on_circles(ds, system, data, notes)
        notes = notes + _conserved(ds, system, data)
    warnings = tuple(
        f"{data}: {entry['outside']} of {entry['total']} {label} lie outside the {system.name} box "
        f"(worst excess {entry['worst_excess']:.3g} at row {entry['worst_index']})"
        for label, entry in ds.box_report(system).items() if entry["outside"])
    return CheckedDataset(ds, system, notes, warnings)


def _conserved(ds: Dataset, system, data: Path) -> tuple[str, ...]:
    """A note on each linear quantity the data conserve (:mod:`..invariants`)."""
    from ..invariants import conserved_directions, explain

    found = conserved_directions(ds.states, ds.next_states, system.angle_indices)
    return (f"{data}: {explain(found, system.state_names)}.",) if found else ()


def _on_circles(ds: Dataset, system, data: Path, notes: tuple[str, ...]):
    """Declared or detected (cos, sin) pairs: the data set and system in angle coordinates (:mod:`..circles`)."""
    from ..circles import detect_circle_pairs, to_angle_coordinates

    if system.observation_pairs:  # already in angle coordinates
        return ds, system, notes
    pairs = system.circle_pairs or detect_circle_pairs(ds.states)
    if not pairs:
        return ds, system, notes
    found = "declared by the card" if system.circle_pairs else "found in the data"
    ds, converted = to_angle_coordinates(ds, system, pairs)
    return ds, converted, notes + (f"{data}: (cos, sin) pairs {found}: {converted.observation.explain()}.",)
