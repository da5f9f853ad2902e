"""Executors run the study's job graph: here, on local worker processes, or as Ray tasks.

The graph per system: data first, then CQL (torch) and the JAX stages (dynamics, policies, MPC),
which need only the data, then the summary in the calling process. On a CPU the JAX stages use one
core well but not two (the tracking rollout of ``L_tr`` is a chain of small dependent matmuls, see
BENCHMARKS.md), and torch must run on one thread, so one system's CQL and another's policies fill
two cores better than one process can.

Every executor runs a job's function unchanged; a job may call :func:`emit` to tell the caller what
it is doing. A worker (a process or a Ray task) runs XLA on one thread, so that two workers do not
fight over two cores; one XLA thread rounds some reductions differently from two, so results agree
with an in-process run only to rounding, while each setting is deterministic. Ray tasks get the same
one-thread setting, so a Ray run gives exactly the results of :class:`ProcessExecutor`.

Jobs and results cross process boundaries by pickling, only between this process and workers it
started (or the Ray cluster it joined), never from a file.
"""

from __future__ import annotations

import abc
import concurrent.futures
import copy
import dataclasses
import multiprocessing
import os
import threading
import time
import traceback
from typing import Any, Callable

#: The worker's XLA setting: one thread (see the module docstring).
WORKER_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

_emit: Callable[[Any], None] | None = None


@dataclasses.dataclass
class Job:
    """``fn(*args)`` once every job named in ``after`` is done; larger ``cost`` starts first."""

    name: str
    fn: Callable[..., Any]
    args: tuple = ()
    after: tuple[str, ...] = ()
    cost: float = 1.0
    #: run in the calling process (for short jobs that need its state), not in a worker
    local: bool = False


class JobFailed(RuntimeError):
    """A worker's exception that could not be sent back as itself."""


def emit(event: Any) -> None:
    """From inside a job: send ``event`` to the caller's ``on_event`` (a no-op where none listens)."""
    if _emit is not None:
        _emit(event)


def _call(name: str, fn: Callable, args: tuple):
    try:
        return "ok", fn(*args), ""
    except BaseException as exc:  # noqa: BLE001  (sent back and re-raised by the caller)
        tb = traceback.format_exc()
        try:  # the pipe rebuilds the exception from its reduction, as a deep copy does
            copy.deepcopy(exc)
        except Exception:  # noqa: BLE001
            exc = JobFailed(f"{type(exc).__name__}: {exc}")
        return "error", exc, tb


class Executor(abc.ABC):
    """Runs a job graph; ``on_event(job_name, event)`` gets ``("started", None)`` when a job starts,
    what it sends with :func:`emit`, in this process, and ``("finished", None)`` when it is done."""

    @abc.abstractmethod
    def run(self, jobs: list[Job], on_event: Callable[[str, Any], None] | None = None,
            results: dict[str, Any] | None = None) -> dict[str, Any]:
        """Each job's result by name. Results go into ``results`` as jobs finish, so a local job can
        read them. A job's exception is raised here, as itself where it can be rebuilt."""


def _check(jobs: list[Job]) -> None:
    names = {j.name for j in jobs}
    for j in jobs:
        missing = set(j.after) - names
        if missing:
            raise ValueError(f"job {j.name!r} waits for unknown jobs {sorted(missing)}")


def _run_local(job: Job, on_event, results: dict[str, Any]) -> None:
    global _emit
    previous = _emit
    _emit = (lambda event: on_event(job.name, event)) if on_event is not None else None
    if on_event is not None:
        on_event(job.name, ("started", None))
    try:
        results[job.name] = job.fn(*job.args)
    finally:
        _emit = previous
    if on_event is not None:
        on_event(job.name, ("finished", None))


class LocalExecutor(Executor):
    """Every job in this process, one after another, in dependency order."""

    def run(self, jobs, on_event=None, results=None):
        _check(jobs)
        results = {} if results is None else results
        pending = list(jobs)
        while pending:
            ready = sorted((j for j in pending if all(a in results for a in j.after)), key=lambda j: -j.cost)
            if not ready:
                raise ValueError(f"jobs {[j.name for j in pending]} wait on each other")
            pending.remove(ready[0])
            _run_local(ready[0], on_event, results)
        return results


class _Pool(Executor):
    """The scheduling shared by worker pools: launch ready jobs, relay events, collect results."""

    workers: int

    @abc.abstractmethod
    def _start(self) -> None: ...

    @abc.abstractmethod
    def _submit(self, job: Job) -> Any: ...

    @abc.abstractmethod
    def _done(self, handle: Any) -> bool: ...

    @abc.abstractmethod
    def _result(self, handle: Any) -> tuple[str, Any, str]: ...

    @abc.abstractmethod
    def _events(self, timeout: float) -> list[tuple[str, Any]]: ...

    @abc.abstractmethod
    def _stop(self, failed: bool) -> None: ...

    @staticmethod
    def _relay(events, on_event) -> None:
        if on_event is not None:
            for name, event in events:
                on_event(name, event)

    def run(self, jobs, on_event=None, results=None):
        _check(jobs)
        results = {} if results is None else results
        pending, running = list(jobs), {}
        self._start()
        failed = True
        try:
            while pending or running:
                ready = sorted((j for j in pending if all(a in results for a in j.after)), key=lambda j: -j.cost)
                for job in ready:
                    if job.local:
                        pending.remove(job)
                        _run_local(job, on_event, results)
                    elif len(running) < self.workers:
                        pending.remove(job)
                        running[job.name] = self._submit(job)
                        if on_event is not None:
                            on_event(job.name, ("started", None))
                if pending and not running and not ready:
                    raise ValueError(f"jobs {[j.name for j in pending]} wait on each other")
                self._relay(self._events(0.2), on_event)
                for name in [n for n, h in running.items() if self._done(h)]:
                    # what the job emitted before it returned is in the queue by now: relay it first
                    self._relay(self._events(0.0), on_event)
                    kind, value, tb = self._result(running.pop(name))
                    if kind == "error":
                        raise value from JobFailed(f"in the worker running {name}:\n{tb}")
                    results[name] = value
                    if on_event is not None:
                        on_event(name, ("finished", None))
            failed = False
        finally:
            self._stop(failed)
        return results


def _init_worker(messages, parent: int) -> None:
    global _emit
    _emit = lambda event: messages.put((_current[0], event))  # noqa: E731
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} {WORKER_XLA_FLAGS}".strip()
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


_current = [""]


def _call_in_worker(name: str, fn: Callable, args: tuple):
    _current[0] = name
    return _call(name, fn, args)


class ProcessExecutor(_Pool):
    """Jobs on ``workers`` spawned processes (:class:`concurrent.futures.ProcessPoolExecutor`).

    Spawned, not forked: a forked JAX runtime deadlocks. A worker quits when the process that started
    it dies, so a killed study leaves no stray training behind. A script that uses this must run
    under ``if __name__ == "__main__":``.
    """

    def __init__(self, workers: int = 2):
        self.workers = int(workers)

    def _start(self):
        ctx = multiprocessing.get_context("spawn")
        # a SimpleQueue writes in the caller's thread, so an event is in the pipe before the job returns
        self._messages = ctx.SimpleQueue()
        self._pool = concurrent.futures.ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker,
                                                            initargs=(self._messages, os.getpid()))
        self._inflight: set[concurrent.futures.Future] = set()

    def _submit(self, job):
        future = self._pool.submit(_call_in_worker, job.name, job.fn, job.args)
        self._inflight.add(future)
        future.add_done_callback(self._inflight.discard)
        return future

    def _done(self, handle):
        return handle.done()

    def _result(self, handle):
        return handle.result()

    def _events(self, timeout):
        out = []
        while not self._messages.empty():
            out.append(self._messages.get())
        if not out and timeout:
            # woken by a job that ends, so that the next starts at once rather than at the next poll
            concurrent.futures.wait(list(self._inflight), timeout, concurrent.futures.FIRST_COMPLETED)
        return out

    def _stop(self, failed):
        if failed:
            # the standard pool cannot stop a running job before Python 3.14 (terminate_workers);
            # its processes are ended here so that a failed study leaves none running
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
        self._pool.shutdown(wait=True, cancel_futures=failed)
        self._messages.close()


def _ray_call(name: str, fn: Callable, args: tuple, messages):
    global _emit
    _emit = (lambda event: messages.put((name, event))) if messages is not None else None
    return _call(name, fn, args)


class RayExecutor(_Pool):
    """Jobs as Ray tasks, one CPU each: on a Ray cluster (``address``) or a local Ray instance.

    Needs the ``ray`` extra, contractlearn installed on every node, and the study folder on a file
    system that every node sees. Tasks run XLA on one thread, as :class:`ProcessExecutor`'s workers do.
    """

    def __init__(self, address: str | None = None, workers: int | None = None, num_cpus: int | None = None):
        self.address, self.num_cpus = address, num_cpus
        self.workers = int(workers) if workers is not None else 0

    def _start(self):
        from ..errors import MissingExtra

        try:
            import ray
            from ray.util.queue import Queue
        except ImportError as exc:
            raise MissingExtra("ray", exc.name or "ray") from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            ray.init(address=self.address, num_cpus=None if self.address else self.num_cpus,
                     include_dashboard=False, log_to_driver=False)
        if not self.workers:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._messages = Queue()
        # the task's own environment, so that it holds on a cluster started by someone else too
        env = {"XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {WORKER_XLA_FLAGS}".strip(), "OPENBLAS_NUM_THREADS": "1"}
        self._task = ray.remote(num_cpus=1, max_retries=0, runtime_env={"env_vars": env})(_ray_call)

    def _submit(self, job):
        return self._task.remote(job.name, job.fn, job.args, self._messages)

    def _done(self, handle):
        ready, _ = self._ray.wait([handle], timeout=0)
        return bool(ready)

    def _result(self, handle):
        return self._ray.get(handle)

    def _events(self, timeout):
        out = []
        try:
            out.extend(self._messages.get_nowait_batch(self._messages.qsize()))
        except Exception:  # noqa: BLE001  (an empty queue raises Empty)
            pass
        if not out:
            time.sleep(timeout)
        return out

    def _stop(self, failed):
        try:
            self._messages.shutdown()
        except Exception:  # noqa: BLE001
            pass
        if self._owns:
            self._ray.shutdown()


def default_workers() -> int:
    """Two on a CPU with at least two cores; one on an accelerator, where each process would claim its memory."""
    import jax

    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(2, os.cpu_count() or 1))


def make_executor(workers: int | None = None, *, kind: str = "local", address: str | None = None) -> Executor:
    """The executor a command line asks for: ``local`` (this process for one worker, a process pool
    for more) or ``ray``."""
    if kind == "ray":
        return RayExecutor(address, workers)
    if kind != "local":
        from ..errors import InputError

        raise InputError("--executor", None, f"expected local or ray, got {kind!r}")
    workers = default_workers() if workers is None else workers
    return ProcessExecutor(workers) if workers > 1 else LocalExecutor()
