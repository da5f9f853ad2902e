"""The executors behind the study: order, results, errors, events, no orphans, and Ray."""

import math
import operator
import os
import signal
import subprocess
import sys
import time

import pytest

from contractlearn.study.executors import Job, LocalExecutor, ProcessExecutor, emit


@pytest.mark.parametrize("executor", [LocalExecutor(), ProcessExecutor(2)], ids=["local", "processes"])
def test_graph_order_results_and_local_jobs(executor):
    seen = {}

    def total():  # runs here, after both workers' jobs, and sees their results
        seen["at_local"] = dict(results)
        return results["a"] + results["b"]

    results = {}
    got = executor.run([Job("a", operator.add, (2, 3)), Job("b", math.factorial, (5,), after=("a",)),
                        Job("sum", total, after=("a", "b"), local=True)], results=results)
    assert got == {"a": 5, "b": 120, "sum": 125}
    assert seen["at_local"] == {"a": 5, "b": 120}


def _tell(n):
    for i in range(n):
        emit(("say", f"step {i}"))
    return n


@pytest.mark.parametrize("executor", [LocalExecutor(), ProcessExecutor(1)], ids=["local", "processes"])
def test_events_reach_the_caller_in_order_and_each_job_finishes(executor):
    events = []
    executor.run([Job("tell", _tell, (3,))], lambda name, event: events.append((name, event)))
    assert events == [("tell", ("started", None)), ("tell", ("say", "step 0")), ("tell", ("say", "step 1")), ("tell", ("say", "step 2")),
                      ("tell", ("finished", None))]


def test_jobs_run_in_other_processes():
    got = ProcessExecutor(1).run([Job("pid", os.getpid)])
    assert got["pid"] != os.getpid()


def test_a_worker_error_is_raised_here_as_itself():
    with pytest.raises(ValueError, match="math domain error"):
        ProcessExecutor(1).run([Job("bad", math.sqrt, (-1.0,))])


def test_unknown_dependency_is_refused():
    with pytest.raises(ValueError, match="unknown jobs"):
        LocalExecutor().run([Job("a", os.getpid, after=("nope",))])


SCRIPT = """
import os, sys, time
from contractlearn.study.executors import Job, ProcessExecutor
results = {}
def show():
    print(results["pid"], flush=True)
if __name__ == "__main__":
    ProcessExecutor(1).run([Job("pid", os.getpid), Job("show", show, after=("pid",), local=True),
                            Job("sleep", time.sleep, (120,), after=("show",))], results=results)
"""


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="reads /proc")
def test_killing_the_caller_stops_its_workers():
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT], stdout=subprocess.PIPE, text=True)
    worker = int(proc.stdout.readline())
    assert _running(worker)  # alive, and sleeping inside its job
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if not _running(worker):
            return
        time.sleep(0.2)
    pytest.fail(f"worker {worker} outlived the killed caller")


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # an unreaped zombie has stopped
    except FileNotFoundError:
        return False


def test_user_errors_cross_processes_as_themselves():
    import pickle

    from contractlearn.errors import CheckpointError, MissingExtra

    err = pickle.loads(pickle.dumps(CheckpointError("run/model.eqx", "sha256", "does not match")))
    assert type(err) is CheckpointError and (err.source, err.field) == ("run/model.eqx", "sha256")
    assert str(err) == "run/model.eqx: field 'sha256': does not match"
    assert "contractlearn[cql]" in str(pickle.loads(pickle.dumps(MissingExtra("cql", "d3rlpy"))))
