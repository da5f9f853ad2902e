"""Test-session settings.

Most of the suite's time is XLA compilation, and many tests (and the CLI subprocesses they start)
compile the same programs: the smoke study's stages, for one. A persistent compilation cache, shared
by the test processes and their children through the environment, compiles each once per session. It
lives in ``.pytest_cache/jax`` (ignored by git) and changes no result: the same executable runs
either way (tests/test_study.py and tests/test_kill_resume.py compare runs bit for bit).
``CONTRACTLEARN_TEST_JAX_CACHE=0`` turns it off.
"""

import os
from pathlib import Path

if os.environ.get("CONTRACTLEARN_TEST_JAX_CACHE", "1") != "0":
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax"))
    # the default (1 s) leaves most of the suite's many small programs uncached
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.05")


def pytest_collection_modifyitems(config, items):
    """The tests marked ``heavy(seconds)`` run first, the longest first. The suite runs in two processes,
    and pytest-xdist hands out tests in collection order: a two-minute test collected last leaves the
    other process idle while it runs, and the suite's wall time grows by most of it. Started first, the
    long ones overlap the rest. ``seconds`` is the test's time in CI, which orders them."""
    def weight(item):
        mark = item.get_closest_marker("heavy")
        return 0.0 if mark is None else -float(mark.kwargs.get("seconds", mark.args[0] if mark.args else 60))
    items.sort(key=weight)
