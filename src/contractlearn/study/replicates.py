"""``reproduce --seeds K``: K full replicates of the study (data, dynamics, policies, baselines, each
from its own seed), and the claims as paired tests across them (:mod:`contractlearn.seed_tests`).

Replicate ``s`` is an ordinary study in ``OUT/seed_S`` with ``StudyConfig.seed = s``, cached and
resumable as any other; ``OUT/seeds.json`` and ``OUT/report.md`` hold the tests across seeds.

First each replicate's data are made (or found). Then, for each system and model of the family, the K
seeds' dynamics models fit together (:func:`~contractlearn.study.stages.fit_together`), vmapped in one
jitted step, and each is written into its replicate as that replicate's own stage would write it.
The replicates' studies then run as one job graph (each job's name tagged with its seed): each finds
its models done and trains its policies, runs MPC, CQL, the evaluations and its report, beside the
others' jobs.

Policies are not batched by default (``batch_policies``). On this 2-core CPU a vmapped policy step
cost more than the seeds' steps one after another (5 drone seeds: 273 ms a step against 38.8 ms for
one), while two seeds in two workers side by side took 53 to 55 ms each: half the vmapped batch's
time per seed (BENCHMARKS.md, "Seeds"). The dynamics batch costs what two workers would (20.0 against
19.2 ms a seed-step), and saves the graph a stage per seed. With ``force`` every replicate redoes
every stage on its own, unbatched.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

from .._io import write_json, write_text
from ..seed_tests import PairedTest, claims_table, seed_claims
from ..results import StudyResult
from .config import StudyConfig


@dataclasses.dataclass(frozen=True)
class ReplicatedStudy:
    """The replicates, by seed, and each system's claims tested across them."""

    seeds: tuple[int, ...]
    replicates: dict[int, StudyResult]
    claims: dict[str, list[PairedTest]]

    def to_json(self) -> dict[str, Any]:
        return {"seeds": list(self.seeds), "folders": [f"seed_{s}" for s in self.seeds],
                "claims": {name: [t.to_json() for t in tests] for name, tests in self.claims.items()},
                "timings_s": {f"seed_{s}": r.timings_s.get("total") for s, r in self.replicates.items()}}


def run_replicates(systems: list, config: StudyConfig, out: Path, seeds: int, *,
                   progress_fn: Callable | None = None, batch_policies: bool = False, **kwargs) -> ReplicatedStudy:
    """Run ``seeds`` replicates, seeds ``config.seed`` onwards, then test the claims across them;
    ``batch_policies`` trains each policy method's seeds as one vmapped batch before the job graph
    (see the module's docstring for why it is off)."""
    from . import plan_study, run_plans, study_executor

    out = Path(out)
    chosen = tuple(range(config.seed, config.seed + seeds))
    force, given, spec = kwargs.get("force", False), kwargs.get("dataset"), kwargs.get("spec")
    resample = kwargs.get("resample_data", True) and given is not None and seeds > 1
    # a given data set is one draw of the robot's episodes: each seed gets its own bootstrap of them, so
    # that the tests across seeds see the data's variation too, not only training's
    data_of = {s: given.bootstrap_episodes(s) if resample else given for s in chosen}
    if seeds > 1 and not force:
        _train_seeds_together(systems, config, out, chosen, data_of, spec, batch_policies)
    # one job graph for every replicate, so that one replicate's CQL runs beside another's evaluations
    # instead of each replicate waiting on its own
    results: dict[str, Any] = {}
    plans = [plan_study(systems, config.replace(seed=s), out / f"seed_{s}", force=force, dataset=data_of[s], spec=spec,
                        tag=f"seed {s}: " if seeds > 1 else "", results=results) for s in chosen]
    runner = study_executor(systems, dataset=given, executor=kwargs.get("executor"), workers=kwargs.get("workers", 1))
    replicates = dict(zip(chosen, run_plans(plans, runner, results, progress_fn)))
    names = list(replicates[chosen[0]].systems)
    claims = {n: seed_claims([replicates[s].systems[n] for s in chosen]) for n in names}
    result = ReplicatedStudy(chosen, replicates, claims)
    write_json(out / "seeds.json", result.to_json())
    lines = [f"# contractlearn study: {seeds} seeds", "",
             f"Seeds {', '.join(map(str, chosen))}, each a full replicate in `seed_S/` (its own {data_text(given, resample)}, "
             "dynamics, policies and baselines), with its own report. The claims below pair the two policies seed "
             "by seed (docs/results.md, contractlearn.seed_tests).", ""]
    for n, tests in claims.items():
        lines += claims_table(n, tests)
    lines += ["Replicates: " + ", ".join(f"[seed {s}](seed_{s}/report.md)" for s in chosen), ""]
    write_text(out / "report.md", "\n".join(lines))
    return result


def data_text(given, resample: bool) -> str:
    """What each replicate's data are, for the report."""
    if given is None:
        return "data, generated from its seed"
    if resample:
        return f"bootstrap of the {given.num_episodes} given episodes, drawn with its seed"
    return "copy of the same given data (resampling turned off: the seeds differ in training only)"


def _train_seeds_together(systems: list, config: StudyConfig, out: Path, seeds: tuple[int, ...], data_of: dict,
                          spec, batch_policies: bool = False) -> None:
    from ..systems import make_system
    from .folder import RunFolder
    from .inputs import dynamics_stages, planned_policies, policy_inputs
    from .jobs import data_job
    from .stages import Context, fit_together, train_together

    for item in systems:
        system = make_system(item) if isinstance(item, str) else item
        ref = item if isinstance(item, str) and data_of[seeds[0]] is None else system
        folders = []
        for s in seeds:
            cfg = config.replace(seed=s)
            folder = RunFolder(out / f"seed_{s}" / system.name)
            written = folder.write_system(spec if spec is not None else (item if isinstance(item, str) else None),
                                          system)
            data_job(ref, cfg.to_json(), str(folder.path), False, written, data_of[s])
            folders.append((cfg, folder))
        stages = [dynamics_stages(system, cfg, folder) for cfg, folder in folders]
        for i in range(len(stages[0])):
            fit_together([per[i] for per in stages], Context(folders[0][1]),
                         checkpoint_dir=out / "batched" / system.name / f"dynamics_{i}")
        if not batch_policies:
            continue
        per_seed = [(cfg, folder, policy_inputs(system, cfg, Context(folder))) for cfg, folder in folders]
        for method, i in planned_policies(config, len(per_seed[0][2].models)):
            stages = [inputs.stage(method, i, cfg, folder) for cfg, folder, inputs in per_seed]
            train_together(stages, Context(per_seed[0][1]),
                           checkpoint_dir=out / "batched" / system.name / f"{method.name}_{i}")
