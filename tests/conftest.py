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


#: the longest tests (seconds on 2 cores, slowest first): started first, so that neither test process is
#: left running one of them alone at the end of the session
LONGEST = ("test_study.py::test_smoke_study_writes_valid_metrics_and_caches",
           "test_verify.py::test_bound_is_never_below_the_exact_rate_at_sampled_points",
           "test_byo.py::test_dataset_only_mode_on_an_independent_csv",
           "test_verify.py::test_the_car_admits_no_verified_box_at_its_reference",
           "test_data_view.py::test_poisoned_true_system_changes_no_policy_and_no_mpc_plan",
           "test_kill_resume.py::test_data_generation",
           "test_contraction.py::test_verifier_rounds_refocus_at_round_ends_and_resume_to_the_same_networks",
           "test_certify.py::test_certificate_says_not_contracting_where_the_averaged_criterion_passes",
           "test_seed_tests.py::test_a_batch_of_seeds_trains_each_seed_as_it_would_train_alone")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST)}

    def key(item):
        name = item.nodeid.split("/")[-1]
        return rank.get(name, len(LONGEST))
    items.sort(key=key)  # stable: every other test keeps its order
