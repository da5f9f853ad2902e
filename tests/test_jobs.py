"""The job runner behind the study's worker processes: order, results, errors, and no orphans."""

import math
import operator
import os
import signal
import subprocess
import sys
import time

import pytest

from contractlearn._jobs import Job, run_jobs


def test_graph_order_results_and_local_jobs():
    seen = {}

    def total():  # runs here, after both workers' jobs, and sees their results
        seen["at_local"] = dict(results)
        return results["a"] + results["b"]

    results = {}
    got = run_jobs([Job("a", operator.add, (2, 3)), Job("b", math.factorial, (5,), after=("a",)),
                    Job("sum", total, after=("a", "b"), local=True)], 2, results=results)
    assert got == {"a": 5, "b": 120, "sum": 125}
    assert seen["at_local"] == {"a": 5, "b": 120}


def test_jobs_run_in_other_processes():
    got = run_jobs([Job("pid", os.getpid)], 1)
    assert got["pid"] != os.getpid()


def test_a_worker_error_is_raised_here_as_itself():
    with pytest.raises(ValueError, match="math domain error"):
        run_jobs([Job("bad", math.sqrt, (-1.0,))], 1)


def test_unknown_dependency_is_refused():
    with pytest.raises(ValueError, match="unknown jobs"):
        run_jobs([Job("a", os.getpid, after=("nope",))], 1)


SCRIPT = """
import os, sys, time
from contractlearn._jobs import Job, run_jobs
results = {}
def show():
    print(results["pid"], flush=True)
run_jobs([Job("pid", os.getpid), Job("show", show, after=("pid",), local=True),
          Job("sleep", time.sleep, (120,), after=("show",))], 1, results=results)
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
