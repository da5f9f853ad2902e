"""The layout of a system's run folder, owned here and shared by the study and the CLI.

```
STUDY/                      metrics.json, report.md, figures/
STUDY/SYSTEM/               system.json (how to rebuild the system), certificate.json, export/,
                            verification.json, verification_POLICY_DYNAMICS.png
    data/                   dataset.npz, dataset.json, stage.json
    dynamics_I/             model.eqx/.json, dynamics.json, stage.json   (I: the model of the family)
    policy_METHOD_I/        policy.eqx/.json, stage.json, evaluation/{stage.json, curves.npz}
    mpc_I/                  stage.json, curves.npz
    bc/, cql/               bc.pt/.json, cql.pt/.json (weights only), stage.json, evaluation/
    .../scenarios/NAME/     one method under one perturbation scenario: stage.json, curves.npz
```
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .._io import read_json_object, write_json
from ..errors import InputError


@dataclasses.dataclass(frozen=True)
class RunFolder:
    """One system's folder of a study (``reproduce --out STUDY`` makes ``STUDY/SYSTEM``)."""

    path: Path
    data: Path = dataclasses.field(init=False)
    dataset_file: Path = dataclasses.field(init=False)
    system_file: Path = dataclasses.field(init=False)
    certificate: Path = dataclasses.field(init=False)
    verification: Path = dataclasses.field(init=False)
    figures: Path = dataclasses.field(init=False)

    def __post_init__(self):
        root = Path(self.path)
        where = {"path": root, "data": root / "data", "dataset_file": root / "data" / "dataset.npz",
                 "system_file": root / "system.json", "certificate": root / "certificate.json",
                 "verification": root / "verification.json",
                 "figures": root.parent / "figures"}
        for name, value in where.items():
            object.__setattr__(self, name, value)

    def dynamics(self, index: int | str = 0) -> Path:
        """Learned model ``index`` of the family, or :data:`VERIFIABLE` (the verifiable model)."""
        return self.path / f"dynamics_{index}"

    def policy(self, method: str, index: int = 0) -> Path:
        return self.path / f"policy_{method}_{index}"

    def evaluation(self, method: str, index: int = 0) -> Path:
        return self.policy(method, index) / "evaluation"

    def mpc(self, index: int = 0) -> Path:
        return self.path / f"mpc_{index}"

    def offline(self, method: str) -> Path:
        """The folder of a d3rlpy baseline (``bc``, ``cql``); its model is ``method.pt``/``.json`` in it."""
        return self.path / method

    @staticmethod
    def scenario(method_folder: Path, scenario: str) -> Path:
        """Where a method (its folder: a policy's, ``mpc_I``, ``bc`` or ``cql``) is evaluated under a scenario."""
        slug = scenario.replace(":", "_").replace("%", "pct").replace("+", "plus").replace("/", "_")
        return Path(method_folder) / "scenarios" / slug

    def policy_file(self, method: str | None = None) -> tuple[Path, str]:
        """A policy's checkpoint and its label: this folder's own (a ``train`` folder), else method's
        (``None``: :meth:`default_policy`)."""
        if (self.path / "policy.json").exists():
            return self.path / "policy", self.path.name
        method = method or self.default_policy("export")
        return self.require_policy(method, "export") / "policy", method

    # --- which policies it holds ----------------------------------------------------------------
    def policies(self, with_metric: bool = False) -> tuple[str, ...]:
        """The policy methods this folder holds (model 0), in the registry's order; ``with_metric``: only
        those with a contraction metric (what ``certify`` and ``verify`` take)."""
        from ..methods import POLICIES

        found = []
        for name in POLICIES:
            header = self.policy(name) / "policy.json"
            if header.exists() and (not with_metric or _has_metric(header)):
                found.append(name)
        return tuple(found)

    def _not_a_system_folder(self) -> None:
        """Raise the error for a folder that is not one system's: a study root names its systems."""
        if not self.path.is_dir():
            raise InputError(self.path, None, "no such folder; expected a system folder of `reproduce` (STUDY/SYSTEM)")
        systems = sorted(p.name for p in self.path.iterdir() if (p / "system.json").exists())
        if systems:
            raise InputError(self.path, None, "is a study folder, not one system's; pass one of its systems: "
                             + ", ".join(str(self.path / s) for s in systems))
        if not (self.system_file.exists() or self.data.exists()):
            raise InputError(self.path, None, "is not a folder of `reproduce` (it has no system.json) nor of `train` "
                             "(no policy.json)")

    def default_policy(self, command: str, with_metric: bool = False) -> str:
        """The policy a command takes when none is named: the rate variant where the folder has it (the one
        trained for rho < 1), else the first it holds."""
        from ..methods import CONTRACTION_RATE

        held = self.policies(with_metric)
        if not held:
            self._not_a_system_folder()
            kind = "contraction policy (a policy with a metric)" if with_metric else "policy"
            raise InputError(self.path, None, f"holds no trained {kind} for `{command}`; it holds "
                             f"{_listing(self.policies())}. {self.train_hint(CONTRACTION_RATE.name)}")
        return CONTRACTION_RATE.name if CONTRACTION_RATE.name in held else held[0]

    def require_policy(self, method: str, command: str, with_metric: bool = False) -> Path:
        """The folder of ``method``'s policy; an error listing what is there, and how to make it, otherwise."""
        folder = self.policy(method)
        if not (folder / "policy.json").exists():
            self._not_a_system_folder()
            raise InputError(self.path, None, f"holds no {folder.name}/ for `{command} --method {method}`; its "
                             f"policies are {_listing(self.policies())}. {self.train_hint(method)}")
        if with_metric and not _has_metric(folder / "policy.json"):
            raise InputError(folder / "policy.json", "metric", f"{method} has no contraction metric for `{command}`; "
                             f"the policies with one are {_listing(self.policies(True))}")
        return folder

    def train_hint(self, method: str) -> str:
        """The command that trains ``method``'s policy into this folder."""
        return (f"To train it here: contractlearn train --method {method} --dynamics {self.dynamics()} "
                f"--data {self.dataset_file} --out {self.policy(method)}")

    def export(self, label: str) -> Path:
        return self.path / "export" / label

    # --- what is in them ------------------------------------------------------------------
    def write_system(self, spec: str | None, system) -> str | None:
        """Record in ``system.json`` how to rebuild the system; return the spec, made portable."""
        from ..systems.custom import portable_spec

        spec = portable_spec(spec)
        write_json(self.system_file, {"spec": spec, "card": system.describe()})
        return spec

    def load_system(self):
        """The system this folder was run with (``system.json``), or ``None`` if it has none."""
        from ..systems import DataSystem, make_system

        path = self.system_file
        if not path.exists():
            return None
        doc = read_json_object(path, what="a JSON object (the system this run was made with)")
        card = doc.get("card")
        if not isinstance(card, dict):
            raise InputError(path, "card", "expected the system card this run was made with")
        if doc.get("spec") and card.get("has_true_dynamics", True):
            return make_system(doc["spec"])
        return DataSystem.from_card(card, str(path))

    def load_dataset(self, system=None):
        from ..data import Dataset

        return Dataset.load(self.dataset_file, system=system)

    def stage_key(self, folder: Path) -> str:
        """The key recorded by a finished stage in ``folder``."""
        return json.loads((folder / "stage.json").read_text())["key"]

    def load_dynamics(self, system, index: int | str = 0):
        from ..dynamics import LearnedDynamics

        return LearnedDynamics.load(self.dynamics(index) / "model", n=system.n, m=system.m)

    def model_of(self, method: str, index: int = 0) -> int | str:
        """The learned model policy ``method`` (its ``index``) was trained on, as :meth:`dynamics` names it:
        what its header records (``model``), else model ``index``. Its learned closed loop is that model's."""
        from ..checkpoint import CheckpointError, read_header

        try:
            recorded = read_header(self.policy(method, index) / "policy", kind="policy").get("model")
        except (CheckpointError, OSError, ValueError):  # the policy's own loader reports what is wrong
            recorded = None
        if recorded is None:
            return index
        if not self.dynamics(recorded).is_dir():
            raise InputError(self.policy(method, index) / "policy.json", "model",
                             f"names {recorded!r}, the model it was trained on, but {self.dynamics(recorded)} "
                             "does not exist")
        return recorded

    def load_policy(self, method: str, system, index: int = 0):
        from ..policy import load_policy

        return load_policy(self.policy(method, index) / "policy", system)

    def _model_splits(self, dataset, index: int | str):
        path = self.dynamics(index) / "dynamics.json"
        try:
            dyn_cfg = json.loads(path.read_text())["config"]
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise InputError(path, "config", f"needed for the model's data split ({exc})") from None
        return dataset.split(seed=int(dyn_cfg.get("split_seed", 0)))

    def dynamics_test_split(self, dataset, index: int | str = 0):
        """The test episodes of model ``index``: neither fitted on nor used to select it."""
        return self._model_splits(dataset, index)[2]

    def dynamics_split(self, dataset, index: int | str = 0):
        """The (train, held-out) episodes of model ``index``: its own split, validation and test together."""
        train, val, test = self._model_splits(dataset, index)
        held = dataclasses.replace(val, **{k: np.concatenate([getattr(val, k), getattr(test, k)])
                                           for k in ("states", "controls", "next_states", "episode_ids")})
        return train, held


#: the :meth:`RunFolder.dynamics` index of the verifiable learned model (``reproduce --verify``)
VERIFIABLE = "verifiable"


def _has_metric(header: Path) -> bool:
    try:
        return bool(json.loads(header.read_text()).get("metric"))
    except (OSError, json.JSONDecodeError, AttributeError):
        return False


def _listing(names) -> str:
    return ", ".join(names) if names else "none"
