"""The registry of methods: every name the study, the CLI, the report and the docs use.

A method is a policy trained on the learned model (an objective, :mod:`contractlearn.contraction`) or a
baseline (MPC on each learned model; CQL and behaviour cloning on the data). Its ``name`` is its key in ``metrics.json``
and in the run folder; ``label`` is how the report and the figures say it.

The CLI's spellings map to methods here, in :func:`from_cli`, and nowhere else.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from .errors import InputError

#: What the contraction policies' L_tr measures of each k-step rollout: its last error (the paper's)
#: or its mean error. Here, not in :mod:`.contraction`, so that the command line names it without JAX.
Tracking = Literal["final", "mean"]


@dataclasses.dataclass(frozen=True)
class Method:
    """A method of the study: its ``name`` (the key in files), its ``label`` (in the report), and
    whether the model-mismatch study evaluates it on every model of the family (``in_family``)."""

    name: str
    label: str
    in_family: bool = False


@dataclasses.dataclass(frozen=True)
class PolicyMethod(Method):
    """A policy trained on the learned model with ``objective``: the class ``loss`` of
    :mod:`contractlearn.contraction`, built with ``loss_args``. The class is named, not imported, so that
    the registry (and ``contractlearn --help``) loads without JAX."""

    loss: str = "PaperLoss"
    loss_args: tuple[tuple[str, object], ...] = ()
    #: settings of :class:`~contractlearn.policy_training.PolicyConfig` the method fixes (its networks'
    #: shapes, a constant metric); the study's own sizes (steps, batches, seed) apply to every method alike
    config_args: tuple[tuple[str, object], ...] = ()
    #: whether the objective learns a contraction metric Theta (its ``uses_metric``; a test checks they agree)
    has_metric: bool = True
    #: whether it trains on the study's verifiable learned model (:data:`contractlearn.dynamics.VERIFIABLE_MODEL`,
    #: the run folder's ``dynamics_verifiable``) rather than on the accurate one
    verifiable_model: bool = False
    #: its training steps, as a multiple of the study's (or of ``train``'s default)
    steps_factor: int = 1

    @property
    def objective(self):
        from . import contraction

        return getattr(contraction, self.loss)(**dict(self.loss_args))


@dataclasses.dataclass(frozen=True)
class MPCMethod(Method):
    """Receding-horizon iLQR on each learned model (needs no training)."""


@dataclasses.dataclass(frozen=True)
class OfflineRLMethod(Method):
    """A d3rlpy algorithm trained on the same data (the ``cql`` extra): ``algorithm`` is the ``kind`` of
    its config in :mod:`contractlearn.offline_rl`. Its folder in a run is its ``name``."""

    algorithm: str = "cql"


CONTRACTION = PolicyMethod("contraction", "contraction (paper loss)", in_family=True, loss="PaperLoss")
CONTRACTION_RATE = PolicyMethod("contraction_rate", "contraction (rate variant)", loss="RateLoss")
#: The rate variant trained also where a verifier must cover: X0, at points a falsifier found (RateLoss)
CONTRACTION_CEGIS = PolicyMethod("contraction_cegis", "contraction (rate, counterexample-guided)",
                                 loss="RateLoss", loss_args=(("region_points", 64),))
#: The rate variant shaped for sound verification (docs/certificate.md): a constant metric, a policy of one
#: layer of 64, a margin below rho = 1 and the falsifier's points in X0, trained on the study's verifiable
#: model for six times the study's steps (at the study's own, rho > 1 on a third of X0). Its
#: closed loop is what ``verify`` can bound over boxes of X0's scale; the paper's networks, and the 256 x 3
#: model, enclose 5 to 13 times wider than they spread.
CONTRACTION_VERIFIABLE = PolicyMethod("contraction_verifiable", "contraction (verifiable: rate, constant metric)",
                                      loss="RateLoss", loss_args=(("margin", 0.12), ("region_points", 64)),
                                      config_args=(("metric_constant", True), ("policy_width", 64),
                                                   ("policy_depth", 1)), verifiable_model=True, steps_factor=6)
CONTRACTION_RATIO = PolicyMethod("contraction_ratio", "contraction (ratio variant)", loss="RatioLoss")
#: The paper's ablation: the paper loss without its contraction penalty (the same L_tr, k and Y)
NO_CONTRACTION = PolicyMethod("no_contraction", "no contraction (paper's ablation)", in_family=True,
                              loss="NoContraction", has_metric=False)
#: A second ablation: no metric, the mean tracking error of 6 s rollouts (close to the evaluation's RMSE)
TRACKING_ONLY = PolicyMethod("tracking_only", "tracking only (mean error, 6 s)", loss="TrackingOnly",
                             has_metric=False)
MPC = MPCMethod("mpc", "MPC (iLQR)", in_family=True)
CQL = OfflineRLMethod("cql", "CQL", algorithm="cql")
BC = OfflineRLMethod("bc", "behaviour cloning", algorithm="bc")

REGISTRY: dict[str, Method] = {m.name: m for m in (CONTRACTION, CONTRACTION_RATE, CONTRACTION_CEGIS,
                                                    CONTRACTION_VERIFIABLE, CONTRACTION_RATIO, NO_CONTRACTION,
                                                    TRACKING_ONLY, MPC, BC, CQL)}
#: The policies a full study trains, in this order.
STUDY_POLICIES: tuple[str, ...] = (CONTRACTION.name, CONTRACTION_RATE.name, NO_CONTRACTION.name, TRACKING_ONLY.name)
POLICIES: tuple[str, ...] = tuple(n for n, m in REGISTRY.items() if isinstance(m, PolicyMethod))
BASELINES: tuple[str, ...] = tuple(n for n, m in REGISTRY.items() if not isinstance(m, PolicyMethod))
#: The contraction objectives by their ``--loss`` spelling.
LOSSES: dict[str, PolicyMethod] = {"paper": CONTRACTION, "rate": CONTRACTION_RATE, "ratio": CONTRACTION_RATIO}


def get(name: str, source: str = "method", field: str | None = None) -> Method:
    """The method named ``name``; an :class:`InputError` naming the known ones otherwise."""
    if name not in REGISTRY:
        raise InputError(source, field, f"unknown method {name!r}; expected one of {sorted(REGISTRY)}")
    return REGISTRY[name]


def label(name: str) -> str:
    return REGISTRY[name].label if name in REGISTRY else name


def from_cli(method: str, loss: str | None = None) -> Method:
    """The method a command line names: ``--method contraction --loss rate`` is ``contraction_rate``;
    a hyphen and an underscore are the same (``no-contraction``)."""
    name = method.strip().replace("-", "_")
    if name == CONTRACTION.name and loss is not None:
        if loss not in LOSSES:
            raise InputError("--loss", None, f"expected one of {sorted(LOSSES)}, got {loss!r}")
        return LOSSES[loss]
    return get(name, "--method")
