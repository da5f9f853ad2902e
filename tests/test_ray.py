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


@pytest.mark.slow  # a two-node cluster and two replicated smoke studies (about two minutes)
def test_replicates_on_a_two_node_ray_cluster_give_the_local_executors_metrics(tmp_path, monkeypatch):
    """``reproduce --seeds 2 --executor ray --address ...`` on a cluster of two one-CPU nodes started
    on this machine (``ray start --head``, then a second node joining it): the replicates' jobs spread
    over both nodes, and every metric equals the local executor's."""
    import secrets
    import socket
    import subprocess
    import sys
    from pathlib import Path

    from contractlearn.study import run_replicates

    ray_cli = str(Path(sys.executable).parent / "ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"127.0.0.1:{port}"
    # Ray's token authentication: the cluster's own token, for its nodes and this driver
    token = tmp_path / "ray_token"
    token.write_text(secrets.token_hex(32))
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    common = ["--num-cpus=1", "--disable-usage-stats", "--node-ip-address=127.0.0.1"]
    config = StudyConfig.smoke().replace(family_systems=(), methods=("contraction", "no_contraction"),
                                         baselines=(), scenarios=())
    run_replicates(["car"], config, tmp_path / "local", 2, executor=ProcessExecutor(2))
    try:
        subprocess.run([ray_cli, "start", "--head", f"--port={port}", "--include-dashboard=false", *common],
                       check=True, capture_output=True)
        subprocess.run([ray_cli, "start", f"--address={address}", *common], check=True, capture_output=True)
        ray.init(address=address, log_to_driver=False)
        try:
            alive = [n for n in ray.nodes() if n["Alive"]]
            assert len(alive) == 2 and all(n["Resources"].get("CPU") == 1 for n in alive)
            executor = RayExecutor(address=address)
            run_replicates(["car"], config, tmp_path / "ray", 2, executor=executor)
            assert executor.workers == 2
        finally:
            ray.shutdown()
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True)
    spans = []  # the replicates' jobs, in seconds from the shared graph's start
    for s in (0, 1):
        local = json.loads((tmp_path / "local" / f"seed_{s}" / "metrics.json").read_text())
        on_ray = json.loads((tmp_path / "ray" / f"seed_{s}" / "metrics.json").read_text())
        assert strip_times(on_ray) == strip_times(local)
        jobs = json.loads((tmp_path / "ray" / f"seed_{s}" / "timeline.json").read_text())["jobs"]
        spans += [(v["start_s"], v["end_s"]) for k, v in jobs.items() if not k.endswith("summary")]
    spans.sort()
    # one CPU per node and one per task: two jobs at once ran on the two nodes
    assert any(later[0] < earlier[1] for earlier, later in zip(spans, spans[1:]))
    seeds = json.loads((tmp_path / "ray" / "seeds.json").read_text())
    assert seeds["claims"] == json.loads((tmp_path / "local" / "seeds.json").read_text())["claims"]
