"""Faults: a full disk, an unwritable folder, missing extras, numerical faults, and code in files."""

import errno
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn import checkpoint as ck
from contractlearn.cli import main
from contractlearn.data import Dataset
from contractlearn.data.generate import DataGenerationFailed, ILQRDataConfig, generate_dataset
from contractlearn.dynamics import DynamicsConfig, fit_dynamics
from contractlearn.errors import CheckpointError, InputError, TrainingDiverged
from contractlearn.systems import define_system, make_system

SRC = Path(__file__).resolve().parents[1] / "src" / "contractlearn"


def _cli(monkeypatch, capsys, *args):
    monkeypatch.setattr(sys, "argv", ["contractlearn", *map(str, args)])
    with pytest.raises(SystemExit) as info:
        main()
    return info.value.code, capsys.readouterr().err


@pytest.fixture(scope="module")
def small_data():
    return generate_dataset(make_system("car"), ILQRDataConfig(episodes=8))


def test_disk_full_during_a_checkpoint_keeps_the_previous_one(tmp_path, small_data, monkeypatch):
    cfg = DynamicsConfig(steps=300, eval_every=100, checkpoint_every=100, width=32, depth=2)
    reference, _ = fit_dynamics(small_data, config=cfg, checkpoint_dir=tmp_path / "ref")
    real = ck.eqx.tree_serialise_leaves
    calls = {"n": 0}

    def fills_the_disk(path, tree):
        calls["n"] += 1
        if calls["n"] == 2:  # the second checkpoint: half the bytes, then ENOSPC
            real(path, tree)
            data = Path(path).read_bytes()
            Path(path).write_bytes(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, tree)

    monkeypatch.setattr(ck.eqx, "tree_serialise_leaves", fills_the_disk)
    with pytest.raises(OSError, match="No space left"):
        fit_dynamics(small_data, config=cfg, checkpoint_dir=tmp_path / "run")
    monkeypatch.setattr(ck.eqx, "tree_serialise_leaves", real)
    header = ck.read_header(tmp_path / "run" / "dynamics_train", kind="dynamics_train")  # hash-checked
    assert header["step"] == 100  # the checkpoint before the fault survives, whole
    assert not [p for p in (tmp_path / "run").iterdir() if ".tmp" in p.name]
    resumed, _ = fit_dynamics(small_data, config=cfg, checkpoint_dir=tmp_path / "run")
    for a, b in zip(jax.tree_util.tree_leaves(reference), jax.tree_util.tree_leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_disk_full_is_a_clear_cli_error(tmp_path, monkeypatch, capsys):
    import contractlearn._io as io

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "dataset.npz"))

    monkeypatch.setattr(io.np, "savez", full)
    code, err = _cli(monkeypatch, capsys, "data", "--system", "car", "--episodes", "2", "--out", tmp_path / "out")
    assert code == 3 and "No space left on device" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "dataset.npz").exists()


def test_unwritable_output_folder(tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    code, err = _cli(monkeypatch, capsys, "data", "--system", "car", "--episodes", "2", "--out", blocker / "out")
    assert code == 3 and "cannot write" in err and str(blocker) in err and "Traceback" not in err
    assert blocker.read_text() == "not a folder"


def test_a_checkpoint_cut_short_is_refused_not_loaded(tmp_path, small_data):
    model, _ = fit_dynamics(small_data, config=DynamicsConfig(steps=20))
    model.save(tmp_path / "model")
    data = (tmp_path / "model.eqx").read_bytes()
    (tmp_path / "model.eqx").write_bytes(data[:-10])
    with pytest.raises(CheckpointError, match="does not match its header"):
        type(model).load(tmp_path / "model")


def test_a_kill_between_the_two_renames_leaves_a_readable_pair(tmp_path, small_data):
    model, _ = fit_dynamics(small_data, config=DynamicsConfig(steps=20))
    model.save(tmp_path / "m")
    old_header = (tmp_path / "m.json").read_text()
    bigger = jax.tree_util.tree_map(lambda a: a + 1 if eqx_array(a) else a, model)
    bigger.save(tmp_path / "m2")
    # the state right after the leaves were renamed and before the header was: new .eqx, old .json, .next.json new
    (tmp_path / "m.eqx").write_bytes((tmp_path / "m2.eqx").read_bytes())
    (tmp_path / "m.next.json").write_text((tmp_path / "m2.json").read_text())
    assert (tmp_path / "m.json").read_text() == old_header
    loaded = type(model).load(tmp_path / "m")
    np.testing.assert_array_equal(np.asarray(jax.tree_util.tree_leaves(loaded)[0]),
                                  np.asarray(jax.tree_util.tree_leaves(bigger)[0]))


def eqx_array(a):
    import equinox as eqx

    return eqx.is_inexact_array(a)


@pytest.mark.parametrize("code", [
    "import sys; sys.modules['gymnasium'] = None\nfrom contractlearn.envs import ContractLearnEnv\nContractLearnEnv('car')",
    "import sys; sys.modules['minari'] = None\nfrom contractlearn.data import Dataset\nimport numpy as np\n"
    "Dataset.from_episodes(np.zeros((3, 3, 4)), np.zeros((3, 2, 2))).to_minari('/tmp/never')",
])
def test_missing_extras_name_the_install_command(code):
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode != 0
    assert "MissingExtra" in result.stderr and "pip install 'contractlearn[" in result.stderr


def test_nan_in_a_dataset_names_row_and_column(tmp_path):
    ds = Dataset.from_episodes(np.zeros((3, 4, 4)), np.zeros((3, 3, 2)))
    states = ds.states.copy()
    states[5, 2] = np.nan
    np.savez(tmp_path / "d.npz", states=states, controls=ds.controls, next_states=ds.next_states, episode_ids=ds.episode_ids)
    with pytest.raises(InputError, match=r"'states'.*non-finite.*row 5, column 2"):
        Dataset.load(tmp_path / "d.npz")


def test_diverging_policy_loss_is_reported_and_no_bad_state_is_saved(tmp_path, small_data):
    from contractlearn import PolicyConfig, train_policy

    system = make_system("car")
    model, _ = fit_dynamics(small_data, config=DynamicsConfig(steps=20))
    broken = jax.tree_util.tree_map(lambda a: a * jnp.nan if eqx_array(a) else a, model)
    with pytest.raises(TrainingDiverged, match="between steps 0 and"):
        train_policy(system, broken, small_data.states, PolicyConfig(steps=200, log_every=50, checkpoint_every=50),
                     checkpoint_dir=tmp_path)
    assert not (tmp_path / "policy_train.json").exists()


def test_diverging_dynamics_loss_is_reported(small_data):
    with pytest.raises(TrainingDiverged):
        fit_dynamics(small_data, config=DynamicsConfig(steps=500, learning_rate=1e9, eval_every=100))


def test_ilqr_that_never_stays_inside_x_says_which_state_left(tmp_path):
    # an unstable scalar system whose starts lie outside a tiny X: every episode is rejected
    system = define_system("unstable", lambda x, u: 3.0 * x + 0.01 * u, state_box=([-0.1], [0.1]),
                           control_box=([-1.0], [1.0]), x_ref=[0.0], initial_box=([0.05], [0.09]), horizon=20)
    with pytest.raises(DataGenerationFailed, match=r"kept 0 of the 4 episodes asked for.*The state furthest out is x0, by up to"):
        generate_dataset(system, ILQRDataConfig(episodes=4, max_rounds=1))


def test_ilqr_that_does_not_converge_is_counted(small_data):
    # one iLQR iteration from the warm start does not reach x_r; the card says how often it did
    ds = generate_dataset(make_system("car"), ILQRDataConfig(episodes=4, max_iter=1, exploration_noise=0.0))
    assert ds.info["reached_fraction"] < 1.0
    assert small_data.info["reached_fraction"] == 1.0


def test_no_reader_unpickles():
    """Every np.load refuses pickles; torch.load appears only in offline_rl.py, and only weights-only; nothing
    uses d3rlpy's pickle loader or its own load_model (whose torch.load trusts the default)."""
    unpicklers = re.compile(r"import pickle|pickle\.loads?\(|torch\.load\(|load_learnable\(|allow_pickle=True|"
                            r"import dill|joblib\.load|load_model\(")
    for path in SRC.rglob("*.py"):
        text = path.read_text()
        for call in re.findall(r"np\.load\([^)]*\)", text):
            assert "allow_pickle=False" in call, f"{path}: {call}"
        found = unpicklers.findall(text)
        if path.name == "offline_rl.py":
            assert sorted(found) == ["import pickle", "torch.load("], found
            assert re.findall(r"torch\.load\([^)]*\)", text) == ['torch.load(path, map_location="cpu", weights_only=True)']
        else:
            assert not found, f"{path}: {found}"
