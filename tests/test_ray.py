"""The study's job graph as Ray tasks on a local Ray instance: the same metrics as local worker processes."""

import json

import pytest

import contractlearn  # noqa: F401
from contractlearn.study import ProcessExecutor, RayExecutor, StudyConfig, run_study
from metrics_util import strip_times

ray = pytest.importorskip("ray")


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
