"""The whole study behind ``contractlearn reproduce``: every stage cached by a hash of its inputs.

Per system: data (iLQR) -> dynamics (and, for the drone, the graded family) -> the policies (the
registry's: contraction with the paper's loss, the certifying rate variant, the contraction-free
ablation) and the baselines (receding-horizon iLQR MPC on the learned model; CQL on the same data, when
the ``cql`` extra is installed) -> evaluation on the true dynamics -> ``metrics.json``
(:class:`~contractlearn.results.StudyResult`), ``report.md`` and ``figures/``.

Modules: :mod:`.config` (the settings), :mod:`.folder` (the run-folder layout), :mod:`.stages` (cached
stages), :mod:`.jobs` (one system's job graph), :mod:`.executors` (where the jobs run).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

from .._io import write_json
from ..data import Dataset
from ..results import StudyResult
from .config import StudyConfig
from .executors import Executor, LocalExecutor, ProcessExecutor, RayExecutor, default_workers, make_executor
from .folder import RunFolder
from .jobs import stage_count, system_jobs

__all__ = ["Executor", "LocalExecutor", "ProcessExecutor", "RayExecutor", "ReplicatedStudy", "RunFolder",
           "StudyConfig", "StudyProgress", "make_executor", "run_replicates", "run_study"]


@dataclasses.dataclass(frozen=True)
class StudyProgress:
    """What ``progress_fn`` is told: stages done of all stages, and what is running now."""

    done: int
    total: int
    running: dict[str, str]

    @property
    def message(self) -> str:
        return " | ".join(self.running.values()) or "study"


@dataclasses.dataclass
class StudyPlan:
    """One study's jobs (its systems', into ``out``), ready to run alone or beside other studies'."""

    out: Path
    config: StudyConfig
    jobs: list
    #: each system's report note, by system name, in the order of the systems
    notes: dict[str, Any]
    total: int
    tag: str = ""


def plan_study(systems: list, config: StudyConfig, out: Path, *, force: bool = False,
               dataset: Dataset | None = None, spec: str | None = None, tag: str = "",
               results: dict[str, Any]) -> StudyPlan:
    """The job graph of one study; ``tag`` prefixes its job names, so that several studies' graphs
    (the replicates of ``--seeds``) run as one. Each summary reads the results from ``results``."""
    from ..systems import make_system

    out = Path(out)
    if dataset is not None and len(systems) != 1:
        raise ValueError("a given dataset belongs to one system")
    jobs, total, notes = [], 0, {}
    for item in systems:
        system = make_system(item) if isinstance(item, str) else item
        folder = RunFolder(out / system.name)
        ref = item if isinstance(item, str) and dataset is None else system
        system_spec = spec if spec is not None else (item if isinstance(item, str) else None)
        written = folder.write_system(system_spec, system)
        jobs += system_jobs(ref, config, folder.path, force, spec=written, given=dataset, results=results, tag=tag)
        notes[system.name] = system.report_note
        total += stage_count(system, config)
    return StudyPlan(out, config, jobs, notes, total, tag)


def run_plans(plans: list[StudyPlan], executor: Executor, results: dict[str, Any],
              progress_fn: Callable[[StudyProgress], None] | None = None) -> list[StudyResult]:
    """Run the plans' jobs as one graph, then write each study's ``metrics.json``, ``report.md`` and
    ``timeline.json`` (when each job started and ended, from this process's clock)."""
    t_start = time.perf_counter()
    state = {"done": 0, "running": {}}
    total = sum(p.total for p in plans)
    timeline: dict[str, dict[str, float]] = {}

    def on_event(job: str, event) -> None:
        kind, value = event
        if kind == "started":
            timeline[job] = {"start_s": time.perf_counter() - t_start}
            return
        if kind == "advance":
            state["done"] += value
        elif kind == "finished":
            state["running"].pop(job, None)
            timeline.setdefault(job, {})["end_s"] = time.perf_counter() - t_start
        else:
            state["running"][job] = value
        if progress_fn is not None:
            progress_fn(StudyProgress(min(state["done"], total), total, dict(state["running"])))

    executor.run([job for p in plans for job in p.jobs], on_event, results)
    elapsed = time.perf_counter() - t_start
    from ..report import write_report

    studies = []
    for p in plans:
        own = {j.name for j in p.jobs}
        write_json(p.out / "timeline.json", {"workers": getattr(executor, "workers", 1),
                                              "jobs": {k: v for k, v in timeline.items() if k in own}})
        timings = {"total": elapsed}
        spans = [v for k, v in timeline.items() if k in own and "start_s" in v and "end_s" in v]
        if len(plans) > 1 and spans:  # replicates share the graph: each its own span, and the graph's wall
            timings = {"total": max(v["end_s"] for v in spans) - min(v["start_s"] for v in spans), "graph": elapsed}
        result = StudyResult({n: results[f"{p.tag}{n} summary"] for n in p.notes}, timings)
        write_json(p.out / "metrics.json", result.to_json())
        write_report(p.out, result, p.config, p.notes)
        studies.append(result)
    return studies


def study_executor(systems: list, *, dataset: Dataset | None = None, executor: Executor | None = None,
                   workers: int | None = 1) -> Executor:
    """``executor``, or the default for these systems: systems given as objects, and a given dataset,
    run in this process; otherwise ``workers`` picks (1: this process, None: :func:`default_workers`)."""
    in_process = dataset is not None or not all(isinstance(item, str) for item in systems)
    if executor is None or in_process:
        executor = LocalExecutor() if in_process else make_executor(default_workers() if workers is None else workers)
    return executor


def run_study(systems: list, config: StudyConfig, out: Path, *, force: bool = False,
              progress_fn: Callable[[StudyProgress], None] | None = None, dataset: Dataset | None = None,
              spec: str | None = None, executor: Executor | None = None,
              workers: int | None = 1) -> StudyResult:
    """Run the study for each system (a spec or an :class:`AbstractSystem`) into ``out``.

    With ``dataset`` (one system only) the study starts from those trajectories instead of generating
    iLQR data. A system without true dynamics (:class:`~contractlearn.systems.DataSystem`) is then
    evaluated closed-loop on the learned model from held-out episodes' first states, and the report says
    what that cannot check.

    ``executor`` runs the job graph (:mod:`.executors`); by default ``workers`` picks one:
    this process for 1, worker processes for more, ``None`` for :func:`default_workers`. Worker
    processes and Ray tasks run XLA on one thread, which rounds some reductions differently from two,
    so their results agree with a one-process run only to rounding (which training can grow to about
    1e-3 in an RMSE); each setting is deterministic. Workers are spawned, so a script that asks for
    them must call this under ``if __name__ == "__main__":``. Systems given as objects, and a given
    dataset, always run in this process.
    """
    results: dict[str, Any] = {}
    plan = plan_study(systems, config, out, force=force, dataset=dataset, spec=spec, results=results)
    runner = study_executor(systems, dataset=dataset, executor=executor, workers=workers)
    return run_plans([plan], runner, results, progress_fn)[0]


from .replicates import ReplicatedStudy, run_replicates  # noqa: E402  (it runs run_study)
