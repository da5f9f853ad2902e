"""The CLI's persistent compilation cache: where it goes, that it fills, and that it changes no result."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from contractlearn.compile_cache import cache_dir

CLI = [sys.executable, "-c", "from contractlearn.cli import main; main()"]


def test_cache_folder_follows_the_environment(tmp_path):
    assert cache_dir({"CONTRACTLEARN_XLA_CACHE": str(tmp_path)}) == tmp_path
    assert cache_dir({"CONTRACTLEARN_XLA_CACHE": "off"}) is None
    assert cache_dir({"CONTRACTLEARN_XLA_CACHE": "0", "JAX_COMPILATION_CACHE_DIR": "/x"}) is None
    assert cache_dir({"JAX_COMPILATION_CACHE_DIR": "/x"}) == Path("/x")
    assert cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "contractlearn" / "xla"


def test_importing_the_library_leaves_jax_cache_settings_alone():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION", "JAX_PERSISTENT"))}
    code = "import contractlearn, jax; print(jax.config.jax_compilation_cache_dir)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "None"


@pytest.mark.slow  # 40 s of cold iLQR compilation; the cache changes no result (tests/conftest.py runs the suite on it)
def test_cli_fills_the_cache_and_a_cached_run_gives_the_same_data(tmp_path):
    cache = tmp_path / "xla"
    env = {**os.environ, "CONTRACTLEARN_XLA_CACHE": str(cache)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", None)  # the CLI's own threshold, not the suite's
    runs = []
    for name in ("first", "second"):
        subprocess.run(CLI + ["data", "--system", "car", "--episodes", "2", "--out", str(tmp_path / name)],
                       env=env, check=True, capture_output=True)
        runs.append(np.load(tmp_path / name / "dataset.npz"))
        if name == "first":
            filled = sorted(p.name for p in cache.iterdir())
            assert any(n.startswith("jit_solve-") for n in filled)  # the batched iLQR solve
            assert len(filled) > 10  # and the small programs under JAX's default 1 s threshold
    assert sorted(p.name for p in cache.iterdir()) == filled  # the second run compiled nothing new
    for key in runs[0].files:
        np.testing.assert_array_equal(runs[0][key], runs[1][key])
    assert json.loads((tmp_path / "second" / "dataset.json").read_text())["episodes"] == 2
