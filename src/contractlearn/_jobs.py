"""Run the study's independent stages side by side, on a pool of worker processes.

The study's stages form a small graph per system: data first, then CQL (torch) and the JAX stages
(dynamics, policies, MPC), which need only the data. On a CPU the JAX stages use one core well but
not two (the tracking rollout of ``L_tr`` is a chain of small dependent matmuls, see BENCHMARKS.md),
and torch must run on one thread, so one system's CQL and another's policies fill two cores better
than one process can.

Workers are spawned, not forked: a forked JAX runtime deadlocks. Each worker runs XLA on one thread,
so that two workers do not fight over two cores, and quits when the process that started it dies, so
that a killed study leaves no stray training behind. A job whose worker raised re-raises in the
caller, as the same exception where it can be rebuilt from its arguments.

Jobs and results cross the process boundary through multiprocessing's pipe, which pickles: only
between this process and the workers it spawned, never from a file.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import copy
import queue as queue_mod
import threading
import time
import traceback
from typing import Any, Callable

_messages = None
_job_name = ""


@dataclasses.dataclass
class Job:
    """``fn(*args)`` in a worker once every job named in ``after`` is done; larger ``cost`` starts first."""

    name: str
    fn: Callable[..., Any]
    args: tuple = ()
    after: tuple[str, ...] = ()
    cost: float = 1.0
    #: run in the calling process (for short jobs that need its state), not in a worker
    local: bool = False


class JobFailed(RuntimeError):
    """A worker's exception that could not be sent back as itself."""


def default_workers() -> int:
    """Two on a CPU with at least two cores; one on an accelerator, where each process would claim its memory."""
    import jax

    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(2, os.cpu_count() or 1))


def report(message: str) -> None:
    """From inside a job: show ``message`` in the caller's progress display."""
    if _messages is not None:
        _messages.put((_job_name, message))


def _init(messages, parent: int) -> None:
    global _messages
    _messages = messages
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1".strip()

    try:  # Linux: the kernel kills this worker the moment its parent dies
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:  # elsewhere, and if the parent died before prctl: poll
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(1.0)

    threading.Thread(target=watch, daemon=True).start()


def _call(name: str, fn: Callable, args: tuple):
    global _job_name
    _job_name = name
    try:
        return "ok", fn(*args), ""
    except BaseException as exc:  # noqa: BLE001  (sent back and re-raised by the caller)
        tb = traceback.format_exc()
        try:  # the pipe rebuilds the exception from its reduction, as a deep copy does
            copy.deepcopy(exc)
        except Exception:  # noqa: BLE001
            exc = JobFailed(f"{type(exc).__name__}: {exc}")
        return "error", exc, tb


def run_jobs(jobs: list[Job], workers: int, *, on_message: Callable[[dict[str, str]], None] | None = None,
             results: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run ``jobs`` (a graph, through ``after``) on ``workers`` processes; return each job's result by name.

    ``on_message(status)`` gets, after every change, the latest message of each running job (its name
    until it reports one). Results
    go into ``results`` (a new dict by default) as jobs finish, so that a local job can read them.
    """
    names = {j.name for j in jobs}
    for j in jobs:
        missing = set(j.after) - names
        if missing:
            raise ValueError(f"job {j.name!r} waits for unknown jobs {sorted(missing)}")
    ctx = multiprocessing.get_context("spawn")
    messages = ctx.Queue()
    pool = ctx.Pool(workers, initializer=_init, initargs=(messages, os.getpid()))
    results = {} if results is None else results
    pending = list(jobs)
    running: dict[str, Any] = {}
    status: dict[str, str] = {}

    def show() -> None:
        if on_message is not None:
            on_message(dict(status))

    try:
        while pending or running:
            ready = sorted((j for j in pending if all(a in results for a in j.after)), key=lambda j: -j.cost)
            for job in ready:
                if job.local:
                    pending.remove(job)
                    status[job.name] = job.name
                    show()
                    results[job.name] = job.fn(*job.args)
                    status.pop(job.name, None)
                    show()
                elif len(running) < workers:
                    pending.remove(job)
                    running[job.name] = pool.apply_async(_call, (job.name, job.fn, job.args))
                    status[job.name] = job.name  # until the job reports
                    show()
            if pending and not running and not ready:
                raise ValueError(f"jobs {[j.name for j in pending]} wait on each other")
            try:
                name, msg = messages.get(timeout=0.2)
                if name in running:
                    status[name] = msg
                    show()
            except queue_mod.Empty:
                pass
            for name in [n for n, r in running.items() if r.ready()]:
                kind, value, tb = running.pop(name).get()
                status.pop(name, None)
                if kind == "error":
                    raise value from JobFailed(f"in the worker running {name}:\n{tb}")
                results[name] = value
                show()
    except BaseException:
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()
    return results
