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


#: The longest tests, longest first (about 60-170 s each on the 2-core CI machine; `scripts/dev test`
#: prints the 15 longest). They start first and the two test processes take one test at a time
#: (`--maxschedchunk 1` in scripts/dev), so the processes finish together instead of one of them
#: running the last long test alone.
LONGEST = (
    "test_byo.py::test_dataset_only_mode_on_an_independent_csv",
    "test_study.py::test_smoke_study_writes_valid_metrics_caches_and_is_deterministic",
    "test_ray.py::test_a_study_on_ray_gives_the_local_executors_metrics",
    "test_byo.py::test_tutorial_runs_at_smoke_size_and_its_system_fits_in_30_lines",
    "test_data_view.py::test_poisoned_true_system_changes_no_policy_and_no_mpc_plan",
    "test_certify.py::test_certificate_says_not_contracting_where_the_averaged_criterion_passes",
    "test_byo.py::test_trained_policy_runs_in_its_environment_and_exports_to_numpy",
    "test_kill_resume.py::test_data_generation",
    "test_kill_resume.py::test_cql_training",
)


def pytest_collection_modifyitems(items):
    def rank(item):
        return next((i for i, name in enumerate(LONGEST) if item.nodeid.endswith(name)), len(LONGEST))

    items.sort(key=rank)  # stable: every other test keeps its place
