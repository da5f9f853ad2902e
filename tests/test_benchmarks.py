"""The benchmarks' own arithmetic, and their ``--quick`` forms, so that none rots unnoticed."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.flops import flops  # noqa: E402


def test_flops_count_every_iteration_of_a_scan_and_a_map():
    # XLA's cost analysis alone counts a loop's body once; a chain of 40 (64 x 256) @ (256 x 256)
    # matmuls is 40 * 2 * 64 * 256 * 256 FLOPs, plus the tanh's and the sum's few
    w = jnp.full((256, 256), 0.01, jnp.float32)
    x = jnp.ones((64, 256), jnp.float32)
    chain = lambda x: jax.lax.scan(lambda c, _: (jnp.tanh(c @ w), None), x, None, length=40)[0].sum()  # noqa: E731
    mapped = lambda x: jax.lax.map(lambda r: r @ w, x, batch_size=16).sum()  # noqa: E731
    matmul = 2 * 64 * 256 * 256
    original = jax.lax.scan
    assert 40 * matmul <= flops(chain, x) <= 40 * matmul * 1.01
    assert matmul <= flops(mapped, x) <= matmul * 1.01
    # outside the counting, scans are left as they were: programs that run keep their loops
    assert jax.lax.scan is original


@pytest.mark.slow
@pytest.mark.parametrize("module", ["step_profile", "seeds", "step_versions"])
def test_benchmark_quick_form_runs_and_writes_its_numbers(module, tmp_path):
    import importlib

    bench = importlib.import_module(f"benchmarks.{module}")
    out = tmp_path / "out.json"
    assert bench.main(["--quick", "--work", str(tmp_path / "work"), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    if module == "step_profile":
        (loss,) = doc["losses"].values()
        # the rollout's FLOPs are k steps of the closed loop, not one
        rollout = loss["parts"]["tracking rollouts"]
        assert rollout["ms"] > 0 and rollout["flops"] > 0.5 * loss["k"] * 2 * loss["n_starts"] * 256 * 256
    elif module == "seeds":
        assert doc["ratio_batch_over_one_seed"] > 0
    else:  # the step in both forms, each timed over chunks after the first
        assert set(doc["median_ms_per_step"]) == {"this scanned paper", "this concurrent paper"}
        assert all(v > 0 for v in doc["median_ms_per_step"].values())


@pytest.mark.slow  # about 5 and 6 minutes here
@pytest.mark.parametrize("module", ["benchmarks", "benchmarks.ratios"])
def test_stage_and_ratio_benchmarks_quick_forms_run_and_agree_with_their_references(module, tmp_path):
    import subprocess

    out = tmp_path / "out.json"
    extra = ["--work", str(tmp_path / "work")] if module == "benchmarks" else []
    subprocess.run([sys.executable, "-m", module, "--quick", "--out", str(out), *extra], check=True,
                   cwd=Path(__file__).resolve().parent.parent)
    doc = json.loads(out.read_text())
    if module == "benchmarks":
        from benchmarks.__main__ import STAGES

        assert set(doc["stages"]) == set(STAGES)
        assert doc["stages"]["ilqr"]["reached_fraction"] > 0.9 and doc["stages"]["policy"]["ms_per_step"] > 0
    else:
        for threads in ("threads_1", "threads_2"):
            jax_step, torch_step = doc[threads]["jax_train_step"], doc[threads]["torch_train_step"]
            # the PyTorch reference computes the same loss on the same networks and batch
            assert jax_step["loss"] == pytest.approx(torch_step["loss"], rel=1e-4)
            assert jax_step["median_s"] > 0 and torch_step["median_s"] > 0
        # MPC's batch plans what a loop over the starts plans
        assert doc["mpc"]["max_input_difference"] < 1e-6
