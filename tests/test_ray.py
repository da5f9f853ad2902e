"""The study's job graph as Ray tasks on a local Ray instance: the executor's order, results and events
and a whole study with the same metrics as local worker processes (both `pytest -m slow`: Ray is the
optional engine, and the same contract runs in CI on the local executors, tests/test_executors.py)."""

import json
import math
import operator

import pytest

import contractlearn  # noqa: F401
from contractlearn.study import ProcessExecutor, RayExecutor, StudyConfig, run_study
from contractlearn.study.executors import Job, emit
from metrics_util import strip_times

ray = pytest.importorskip("ray")


@pytest.mark.slow  # 30 to 60 s on a loaded CI machine (module docstring)
def test_ray_tasks_keep_the_graph_order_results_and_events():
    """The executor contract of test_executors.py, on Ray tasks: a job runs after those it needs and sees
    their results, a local job runs here, and a task's events reach the caller in order."""
    results, events = {}, []

    def tell(n):  # nested, so that Ray ships it by value (the workers cannot import this test module)
        for i in range(n):
            emit(("say", f"step {i}"))
        return n

    def total():
        return results["a"] + results["b"]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        got = RayExecutor().run([Job("a", operator.add, (2, 3)), Job("b", math.factorial, (5,), after=("a",)),
                                 Job("sum", total, after=("a", "b"), local=True), Job("tell", tell, (3,))],
                                lambda name, event: events.append((name, event)), results=results)
    finally:
        ray.shutdown()
    assert got == {"a": 5, "b": 120, "sum": 125, "tell": 3}
    told = [e for name, e in events if name == "tell"]
    assert told == [("started", None), ("say", "step 0"), ("say", "step 1"), ("say", "step 2"), ("finished", None)]


@pytest.mark.slow  # two smoke studies (about 80 s); the executor contract on Ray is the test above
def test_a_study_on_ray_gives_the_local_executors_metrics(tmp_path):
    # the smallest study with every kind of JAX stage: iLQR data, dynamics, a policy and its
    # evaluation, each a Ray task; both executors run XLA on one thread per task, so bit for bit
    config = StudyConfig.smoke().replace(family_systems=(), methods=("contraction",), baselines=(), scenarios=())
    run_study(["car"], config, tmp_path / "local", executor=ProcessExecutor(2))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        seen = []
        run_study(["car"], config, tmp_path / "ray", executor=RayExecutor(),
                  progress_fn=lambda p: seen.append((p.done, p.total)))
    finally:
        ray.shutdown()
    local = json.loads((tmp_path / "local" / "metrics.json").read_text())
    on_ray = json.loads((tmp_path / "ray" / "metrics.json").read_text())
    assert set(local["methods"]) == {"contraction"}
    assert strip_times(on_ray) == strip_times(local)
    # the stage counts came back from the tasks: every stage, once
    assert seen[-1] == (4, 4)
