"""The study's settings: :class:`StudyConfig`, with the full, quick and smoke sizes."""

from __future__ import annotations

import dataclasses

from .. import methods as registry
from ..config import FrozenConfig
from ..contraction import Tracking, default_tracking
from ..errors import InputError
from ..methods import MPCMethod, OfflineRLMethod, PolicyMethod
from ..mpc import MPCConfig
from ..scenarios import SCENARIOS


@dataclasses.dataclass(frozen=True)
class StudyConfig(FrozenConfig):
    episodes: int = 200
    #: iLQR iterations per data episode (the solver's default; fewer give rougher but still feedback-tracked data)
    data_max_iter: int = 100
    #: The fewest data episodes kept inside X, as a fraction of ``episodes`` (ILQRDataConfig.min_kept)
    data_min_kept: float = 0.5
    dynamics_steps: int = 3000
    #: Windows per dynamics training step (None: :class:`DynamicsConfig`'s default).
    dynamics_batch: int | None = None
    policy_steps: int = 2000
    #: Points of D' per policy training step, and tracking starts drawn from X0 per step (None:
    #: :class:`PolicyConfig`'s defaults).
    policy_batch: int | None = None
    policy_starts: int | None = None
    #: What the contraction policies' L_tr measures of each rollout (:class:`PolicyConfig`'s
    #: ``tracking``): its final error, the paper's, or its mean error. None: each system's
    #: :func:`~contractlearn.contraction.default_tracking` (the paper's on the paper's systems).
    tracking: Tracking | None = None
    family_size: int = 5
    family_systems: tuple[str, ...] = ("drone",)
    #: Whether the family's members keep the first member's network, graded by data and steps alone
    #: (:func:`~contractlearn.dynamics.family_configs`); the full study grades the network too.
    family_shared_network: bool = False
    n_starts: int = 256
    #: Baselines, among the registry's: "mpc" (on each learned model), "bc" and "cql" (both need the cql
    #: extra; skipped, with a note, without it).
    baselines: tuple[str, ...] = registry.BASELINES
    mpc: MPCConfig = MPCConfig()
    cql_steps: int = 5000
    bc_steps: int = 5000
    seed: int = 0
    #: The policies trained, among the registry's policies; the paper's contraction policy is required.
    methods: tuple[str, ...] = registry.STUDY_POLICIES
    #: The perturbation scenarios every method is evaluated under, on the true dynamics
    #: (:mod:`contractlearn.scenarios`; "shift" stands for each parameter shift the system declares).
    scenarios: tuple[str, ...] = SCENARIOS
    #: Boxes bounded by each sound verification of the verifiable policy (``reproduce --verify``;
    #: :mod:`.verification`), on its learned closed loop and, where there is one, the true loop. 0: none.
    verify_boxes: int = 0
    #: Weight of the MPC teacher (:mod:`contractlearn.teacher`; ``PolicyConfig.teacher_weight``): MPC's
    #: closed loops on each learned model from starts in X0, which every policy of the study is pulled
    #: toward alike. For robots whose inputs saturate, where a policy must swing up (docs/results.md).
    #: 0: none, the paper's method as it stands.
    teacher_weight: float = 0.0
    #: The metric's bound gamma (``PolicyConfig.gamma``) of every policy with a state-dependent metric, and
    #: the rate variant's margin (``RateLoss.margin``); None: their defaults. A loop that must swing needs a
    #: metric whose scale changes more along the swing than gamma 1 allows (docs/results.md).
    metric_gamma: float | None = None
    rate_margin: float | None = None

    def __post_init__(self):
        policies = registry.POLICIES
        unknown = sorted(set(self.methods) - set(policies))
        if unknown or registry.CONTRACTION.name not in self.methods:
            raise InputError("StudyConfig", "methods", f"expected names among {sorted(policies)}, including "
                                                       f"{registry.CONTRACTION.name!r}; got {list(self.methods)}")
        unknown = sorted(set(self.scenarios) - set(SCENARIOS))
        if unknown:
            raise InputError("StudyConfig", "scenarios", f"expected names among {list(SCENARIOS)}; got "
                                                         f"{list(self.scenarios)}")
        if self.metric_gamma is not None and not self.metric_gamma > 0.0:
            raise InputError("StudyConfig", "metric_gamma", f"expected gamma > 0, got {self.metric_gamma}")
        if self.rate_margin is not None and not 0.0 <= self.rate_margin < 1.0:
            raise InputError("StudyConfig", "rate_margin", f"expected a margin in [0, 1), got {self.rate_margin}")
        if not self.teacher_weight >= 0.0:
            raise InputError("StudyConfig", "teacher_weight", f"expected a weight >= 0, got {self.teacher_weight}")
        if self.verify_boxes < 0 or (self.verify_boxes and registry.CONTRACTION_VERIFIABLE.name not in self.methods):
            raise InputError("StudyConfig", "verify_boxes", f"expected 0, or a positive number of boxes with "
                                                            f"{registry.CONTRACTION_VERIFIABLE.name!r} among the methods; "
                                                            f"got {self.verify_boxes} with {list(self.methods)}")
        unknown = sorted(set(self.baselines) - set(registry.BASELINES))
        if unknown:
            raise InputError("StudyConfig", "baselines", f"expected names among {sorted(registry.BASELINES)}; "
                                                         f"got {list(self.baselines)}")

    @property
    def policies(self) -> list[PolicyMethod]:
        return [registry.REGISTRY[n] for n in self.methods]  # type: ignore[misc]

    @property
    def fits_verifiable_model(self) -> bool:
        """Whether a policy of the study trains on the verifiable model, which each system then fits."""
        return any(m.verifiable_model for m in self.policies)

    @property
    def mpc_method(self) -> MPCMethod | None:
        return next((m for m in self.baseline_methods if isinstance(m, MPCMethod)), None)

    @property
    def offline_methods(self) -> list[OfflineRLMethod]:
        """The baselines trained by d3rlpy on the data (BC, CQL), in the order given."""
        return [m for m in self.baseline_methods if isinstance(m, OfflineRLMethod)]

    def offline_config(self, method: OfflineRLMethod):
        """The d3rlpy settings of ``method`` in this study: its steps, and the study's seed."""
        from ..offline_rl import OfflineRLConfig

        steps = {"cql": self.cql_steps, "bc": self.bc_steps}[method.algorithm]
        return OfflineRLConfig.member(method.algorithm)(steps=steps, seed=self.seed)

    @property
    def baseline_methods(self) -> list:
        return [registry.REGISTRY[n] for n in self.baselines]

    def tracking_of(self, system_name: str) -> Tracking:
        """The form of L_tr the system's contraction policies train with."""
        return self.tracking or default_tracking(system_name)

    def family_size_of(self, system_name: str) -> int:
        """How many learned models the system gets: the graded family, or one."""
        return self.family_size if system_name in self.family_systems else 1

    @classmethod
    def smoke(cls, seed: int = 0) -> "StudyConfig":
        """A tiny study for tests: exercises every stage in about a minute, results meaningless. Of the
        policies it trains the paper loss, the rate variant and the paper's ablation (the tracking-only
        policy is one more policy stage, and a test's minute)."""
        return cls(episodes=6, dynamics_steps=100, policy_steps=20, family_size=2, n_starts=16, cql_steps=20,
                   bc_steps=20, mpc=MPCConfig(horizon=5, max_iter=1), scenarios=(), seed=seed,
                   methods=(registry.CONTRACTION.name, registry.CONTRACTION_RATE.name, registry.NO_CONTRACTION.name))

    @classmethod
    def quick(cls, seed: int = 0) -> "StudyConfig":
        """A first look in about three minutes: less data and training, 64 starts, no rate variant and no
        tracking-only policy, no perturbation scenario, and MPC and BC the baselines. CQL learns nothing
        in the few steps such a budget allows (0% stabilised after 20 or 60 steps), so a quick CQL row
        would read as a verdict on CQL that no run supports; ``cql_steps`` is kept for ``--baselines
        mpc,bc,cql``. BC, a regression, learns in 500 steps (docs/baselines.md). The scenarios (``--scenarios
        delay`` puts one back) cost 20 s of its work, BC 8 s of its wall time."""
        return cls(episodes=24, data_max_iter=40, dynamics_steps=400, dynamics_batch=256, policy_steps=200,
                   policy_batch=256, policy_starts=16, family_size=2, family_shared_network=True, n_starts=64,
                   baselines=(registry.MPC.name, registry.BC.name), cql_steps=20, bc_steps=500,
                   methods=(registry.CONTRACTION.name, registry.NO_CONTRACTION.name), scenarios=(), seed=seed)
