"""One verification of a run folder's policy, written into the folder: what ``contractlearn verify`` and
the study's verification job (``reproduce --verify``) both do.

The learned closed loop also gets the transfer to the robot (:mod:`.transfer`): the model's error on the
folder's data set, and its split-conformal bound on the model's test episodes, which it was neither fitted
on nor selected by.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Callable

from .branch import Partition
from .verify import Verification, VerifyConfig, verify_policy


@dataclasses.dataclass(frozen=True)
class VerificationRun:
    """A verification and where it was written: ``json`` (the folder's ``verification.json``, which holds
    one entry per policy and closed loop), ``boxes`` (the search's leaves, scaled coordinates) and
    ``figure`` (slices through x_r)."""

    result: Verification
    partition: Partition
    json: Path
    boxes: Path
    figure: Path


def entry_key(policy: str, dynamics: str) -> str:
    """The entry of ``verification.json`` that holds ``policy`` on the ``dynamics`` closed loop."""
    return f"{policy}/{dynamics}"


def record(folder, policy: str, dynamics: str, result_json: dict) -> Path:
    """Put one verification into the folder's ``verification.json``, keeping the other entries."""
    from .._io import write_json

    doc = json.loads(folder.verification.read_text()) if folder.verification.exists() else {}
    doc[entry_key(policy, dynamics)] = result_json
    write_json(folder.verification, doc)
    return folder.verification


def verify_run(folder, policy: str, dynamics: str = "learned", *, region=None, config: VerifyConfig = VerifyConfig(),
               progress: Callable[[dict], None] | None = None, system=None) -> VerificationRun:
    """Verify ``policy`` of the run folder ``folder`` (a :class:`~contractlearn.study.RunFolder`) on its
    ``dynamics`` closed loop over ``region`` (default X0), and write the result, the boxes and the figure.
    ``system``: the folder's system, where the caller has loaded it already."""
    import jax.numpy as jnp

    from .._io import write_npz
    from ..errors import InputError
    from ..policy import cast_floats
    from .figure import plot_slices
    from .transfer import ModelErrorData

    system = system or folder.load_system()
    if system is None:
        raise InputError(folder.system_file, None, "verify needs the run's system.json (a folder of `reproduce`)")
    index = folder.model_of(policy)  # its learned closed loop is the model it was trained on
    model = folder.load_dynamics(system, index)
    pol, met, _ = folder.load_policy(policy, system)
    data = calibration = None
    if dynamics == "learned":  # the model's error on the data: what carries the guarantee to the robot
        ds = folder.load_dataset(system)
        model64 = cast_floats(model, jnp.float64)
        data = ModelErrorData.of(system, model64, ds.states, ds.controls, ds.next_states)
        test = folder.dynamics_test_split(ds, index)
        calibration = ModelErrorData.of(system, model64, test.states, test.controls, test.next_states)
    result, part = verify_policy(system, model, pol, met, dynamics=dynamics, region=region, config=config,
                                 progress=progress, data=data, calibration=calibration)
    path = record(folder, policy, dynamics, result.to_json())
    leaves = part.leaves
    boxes = folder.path / f"verification_{policy}_{dynamics}.npz"
    write_npz(boxes, lo=part.lo[leaves], hi=part.hi[leaves], verdict=part.verdict[leaves], bound=part.bound[leaves],
              g_lo=part.g_lo[leaves], g_hi=part.g_hi[leaves], rho_center=part.rho_center[leaves])
    z_ref = met.scaling.to_scaled(system.x_ref)
    figure = plot_slices(part, z_ref, met.scaling, system.state_names,
                         folder.path / f"verification_{policy}_{dynamics}.png",
                         f"{system.name}, {policy}, {dynamics} closed loop: rho <= {config.beta} verified")
    return VerificationRun(result, part, path, boxes, figure)
