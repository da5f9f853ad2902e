"""SIGKILL at a random point of each long stage, then the same command again: the result equals an
uninterrupted run's, bit for bit, and at most one checkpoint interval of work is lost."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from metrics_util import strip_times

CLI = [sys.executable, "-c", "from contractlearn.cli import main; main()"]
ENV = {**os.environ, "PYTHONHASHSEED": "0"}


def _run(args, timeout=600):
    result = subprocess.run(CLI + args, capture_output=True, text=True, env=ENV, timeout=timeout)
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def _kill_when(args, ready, delay_range=(0.0, 2.0), timeout=300):
    """Start the command, wait until ``ready()`` (a checkpoint exists), wait a random extra delay, SIGKILL."""
    proc = subprocess.Popen(CLI + args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV)
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"finished before the kill point: {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("no checkpoint appeared")
        time.sleep(0.05)
    delay = random.Random(os.getpid()).uniform(*delay_range)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the command ended before it was killed; the test proves nothing"
    return delay


def _no_temporaries(folder: Path):
    left = [p for p in folder.rglob("*") if ".tmp" in p.name]
    return left


@pytest.fixture(scope="module")
def car_data(tmp_path_factory):
    """The training stages need data, not iLQR's (whose own kill is test_data_generation's)."""
    from contractlearn.systems import Car
    from random_episodes import random_input_episodes

    out = tmp_path_factory.mktemp("data")
    random_input_episodes(Car()).save(out)
    return out


@pytest.mark.slow  # 74 to 93 s of a loaded CI machine: three CLI runs; CI's SIGKILL test is test_executors.py's
def test_data_generation(tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    args = ["data", "--system", "car", "--episodes", "64", "--seed", "1", "--out"]
    _run(args + [str(ref)])
    _kill_when(args + [str(run)], lambda: (run / "data_progress.npz").exists(), (0.0, 1.5))
    assert not (run / "dataset.npz").exists()
    with np.load(run / "data_progress.npz") as f:  # what survived the kill: whole chunks only
        saved = f["kept_x"].shape[0]
    assert saved % 32 == 0 or saved == 64
    _run(args + [str(run)])
    with np.load(ref / "dataset.npz") as a, np.load(run / "dataset.npz") as b:
        for k in ("states", "controls", "next_states", "episode_ids"):
            np.testing.assert_array_equal(a[k], b[k])
    assert _no_temporaries(run) == []


@pytest.mark.slow  # the same resumable loop (training.py) as the policy's, killed in test_policy_training
def test_dynamics_training(tmp_path, car_data):
    ref, run = tmp_path / "ref", tmp_path / "run"
    args = ["fit-dynamics", "--data", str(car_data), "--steps", "750", "--checkpoint-every", "250", "--out"]
    _run(args + [str(ref)])
    ck = run / "dynamics_train.json"
    _kill_when(args + [str(run)], ck.exists, (0.0, 3.0))
    assert not (run / "model.eqx").exists()
    step_at_kill = json.loads(ck.read_text())["step"]
    assert step_at_kill >= 250
    _run(args + [str(run)])
    assert (ref / "model.eqx").read_bytes() == (run / "model.eqx").read_bytes()
    assert _no_temporaries(run) == []


@pytest.mark.slow  # the same loop resumes bit for bit in test_contraction.py
def test_policy_training(tmp_path, car_data):
    dyn = tmp_path / "dyn"
    _run(["fit-dynamics", "--data", str(car_data), "--steps", "100", "--out", str(dyn)])
    ref, run = tmp_path / "ref", tmp_path / "run"
    args = ["train", "--method", "contraction", "--loss", "paper", "--dynamics", str(dyn), "--data", str(car_data),
            "--steps", "400", "--checkpoint-every", "100", "--out"]
    _run(args + [str(ref)])
    ck = run / "policy_train.json"
    _kill_when(args + [str(run)], ck.exists, (0.0, 3.0))
    assert not (run / "policy.eqx").exists()
    # the log is written every 100 steps, the checkpoint every 100: at most one interval is lost
    logged = [json.loads(line)["step"] for line in (run / "train.jsonl").read_text().splitlines()]
    assert max(logged) - json.loads(ck.read_text())["step"] <= 100
    _run(args + [str(run)])
    assert (ref / "policy.eqx").read_bytes() == (run / "policy.eqx").read_bytes()
    ref_log = [json.loads(line) for line in (ref / "train.jsonl").read_text().splitlines()]
    run_log = [json.loads(line) for line in (run / "train.jsonl").read_text().splitlines()]
    assert [e["step"] for e in ref_log] == [e["step"] for e in run_log]
    assert _no_temporaries(run) == []


@pytest.mark.slow  # three smoke studies; each stage's marker protocol is checked in test_study.py
def test_reproduce(tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    args = ["reproduce", "--system", "car", "--smoke", "--no-family", "--baselines", "", "--workers", "2", "--out"]
    _run(args + [str(ref)])
    _kill_when(args + [str(run)], (run / "car" / "dynamics_0" / "stage.json").exists, (0.0, 4.0))
    assert not (run / "metrics.json").exists()
    _run(args + [str(run)])
    a = json.loads((ref / "metrics.json").read_text())
    b = json.loads((run / "metrics.json").read_text())
    assert strip_times(a) == strip_times(b)
    assert _no_temporaries(run) == []


CQL_SCRIPT = """
import sys
import numpy as np
import contractlearn as cl
from contractlearn.offline_rl import CQLConfig, train_offline
from contractlearn.data import Dataset
out = sys.argv[1]
system = cl.load_system("car")
ds = Dataset.load(sys.argv[2])
cfg = CQLConfig(steps=600, checkpoint_every=100, batch_size=32, hidden=(32, 32), log_every=100)
res = train_offline(ds, system, cfg, checkpoint_dir=out)
x = np.linspace(np.asarray(system.state_box.low), np.asarray(system.state_box.high), 50).astype(np.float32)
np.save(out + "/pred.npy", res.algo.predict(x))
"""


@pytest.mark.slow  # d3rlpy's own loop, killed and resumed (about 55 s); the study-level resume is test_reproduce
def test_cql_training(tmp_path, car_data):
    pytest.importorskip("d3rlpy")
    script = [sys.executable, "-c", CQL_SCRIPT]

    def run(out):
        result = subprocess.run(script + [str(out), str(car_data)], capture_output=True, text=True, env=ENV, timeout=600)
        assert result.returncode == 0, result.stderr

    ref, killed = tmp_path / "ref", tmp_path / "run"
    run(ref)
    proc = subprocess.Popen(script + [str(killed), str(car_data)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV)
    while not (killed / "cql_train.json").exists():
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        time.sleep(0.05)
    time.sleep(random.Random(os.getpid()).uniform(0.0, 1.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL and not (killed / "pred.npy").exists()
    assert json.loads((killed / "cql_train.json").read_text())["step"] < 600
    run(killed)
    np.testing.assert_array_equal(np.load(ref / "pred.npy"), np.load(killed / "pred.npy"))
    assert _no_temporaries(killed) == []
