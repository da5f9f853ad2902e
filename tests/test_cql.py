"""CQL baseline: the MDP built from our data, a short fit whose actions lie in U, safe loading, and
the message when the extra is missing."""

import sys

import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn.data import Dataset
from contractlearn.errors import CheckpointError, MissingExtra
from contractlearn.systems import Car


def _tiny(episodes=4, t=10, seed=0):
    rng = np.random.default_rng(seed)
    car = Car()
    lo, hi = np.asarray(car.state_box.low), np.asarray(car.state_box.high)
    x = lo + (hi - lo) * rng.uniform(size=(episodes, t + 1, car.n))
    u = np.asarray(car.control_box.high) * rng.uniform(-1, 1, size=(episodes, t, car.m))
    return Dataset.from_episodes(x, u, system_name="car"), car


def test_missing_extra_says_what_to_install(monkeypatch):
    from contractlearn import cql

    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # makes `import d3rlpy` raise ImportError
    with pytest.raises(MissingExtra) as err:
        cql.train_cql(*_tiny())
    assert "pip install 'contractlearn[cql]'" in str(err.value)


def test_cli_missing_extra_exits_with_the_message(monkeypatch, tmp_path, capsys):
    from contractlearn.cli import main

    ds, _ = _tiny()
    ds.save(tmp_path)
    monkeypatch.setitem(sys.modules, "d3rlpy", None)
    monkeypatch.setattr(sys, "argv", ["contractlearn", "train", "--method", "cql", "--data", str(tmp_path), "--out", str(tmp_path / "cql")])
    with pytest.raises(SystemExit) as ex:
        main()
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert "contractlearn[cql]" in err and "Traceback" not in err


d3rlpy = pytest.importorskip("d3rlpy")


def test_mdp_rewards_and_episode_ends():
    from contractlearn.cql import to_mdp_dataset

    ds, car = _tiny(episodes=3, t=5)
    mdp = to_mdp_dataset(ds, car)
    assert len(mdp.episodes) == 3
    for ep, (x, u) in zip(mdp.episodes, ds.episodes()):
        np.testing.assert_allclose(ep.rewards[:, 0], -np.linalg.norm(x[1:] - np.asarray(car.x_ref), axis=1), rtol=1e-6)
        assert not ep.terminated  # a timeout at the horizon, never a terminal state
        np.testing.assert_allclose(ep.observations, x[:-1].astype(np.float32))


def test_short_fit_acts_inside_u_and_reloads_identically(tmp_path):
    import torch

    from contractlearn.cql import CQLConfig, CQLController, load_cql, save_cql, train_cql

    assert torch.get_num_threads() == 1
    ds, car = _tiny()
    cfg = CQLConfig(steps=200, batch_size=32, hidden=(32, 32), log_every=100)
    calls = []
    res = train_cql(ds, car, cfg, progress=lambda s, t, i: calls.append(s))
    assert calls == [100, 200]
    rng = np.random.default_rng(1)
    # states far outside X as well: the policy must still answer inside U
    xs = 3.0 * np.asarray(car.state_box.high) * rng.uniform(-1, 1, size=(64, car.n))
    ctrl = CQLController(res.algo, car)
    u, _ = ctrl.act(ctrl.reset(xs), xs)
    lo, hi = np.asarray(car.control_box.low), np.asarray(car.control_box.high)
    assert ((u >= lo) & (u <= hi)).all()
    raw = res.algo.predict(xs.astype(np.float32))
    assert ((raw >= lo - 1e-5) & (raw <= hi + 1e-5)).all()  # in U by construction, before any clip
    save_cql(tmp_path / "cql", res.algo, car, cfg)
    again = load_cql(tmp_path / "cql", car)
    np.testing.assert_array_equal(again.predict(xs.astype(np.float32)), raw)


def test_tampered_model_file_is_refused(tmp_path):
    from contractlearn.cql import CQLConfig, load_cql, save_cql, train_cql
    from contractlearn.systems import Drone

    ds, car = _tiny()
    cfg = CQLConfig(steps=2, batch_size=8, hidden=(8,))
    save_cql(tmp_path / "cql", train_cql(ds, car, cfg).algo, car, cfg)
    with open(tmp_path / "cql.pt", "ab") as f:
        f.write(b"tampered")
    with pytest.raises(CheckpointError, match="sha256|does not match"):
        load_cql(tmp_path / "cql", car)
    with pytest.raises(CheckpointError, match="n = 4, the system 10"):
        (tmp_path / "cql.pt").unlink()
        save_cql(tmp_path / "cql", train_cql(ds, car, cfg).algo, car, cfg)
        load_cql(tmp_path / "cql", Drone())


class _RunsCode:
    """Unpickling this calls ``exec``: what a planted model file would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


def test_a_planted_pickle_is_refused_without_running(tmp_path):
    """A pickle that runs code when loaded, planted under the model's name with a header that vouches
    for it (hash and all), as anyone who edits a run folder could: loading refuses it, and its code
    never runs. The same for the training checkpoint."""
    import json
    import pickle

    from contractlearn._io import file_sha256
    from contractlearn.cql import CQLConfig, load_cql, save_cql, train_cql

    ds, car = _tiny()
    cfg = CQLConfig(steps=2, batch_size=8, hidden=(8,), checkpoint_every=1)
    save_cql(tmp_path / "cql", train_cql(ds, car, cfg, checkpoint_dir=tmp_path).algo, car, cfg)
    marker = tmp_path / "marker"
    for weights, header in ((tmp_path / "cql.pt", tmp_path / "cql.json"),
                            (tmp_path / "cql_train.pt", tmp_path / "cql_train.json")):
        weights.write_bytes(pickle.dumps(_RunsCode(marker)))
        doc = json.loads(header.read_text())
        header.write_text(json.dumps({**doc, "sha256": file_sha256(weights)}))
    with pytest.raises(CheckpointError, match="weights-only"):
        load_cql(tmp_path / "cql", car)
    with pytest.raises(CheckpointError, match="weights-only"):
        train_cql(ds, car, cfg, checkpoint_dir=tmp_path)
    assert not marker.exists()


def test_same_seed_gives_the_same_cql_policy():
    from contractlearn.cql import CQLConfig, train_cql

    ds, car = _tiny()
    cfg = CQLConfig(steps=20, batch_size=16, hidden=(16,), seed=3)
    xs = np.asarray(ds.states[:8], np.float32)
    a = train_cql(ds, car, cfg).algo.predict(xs)
    b = train_cql(ds, car, cfg).algo.predict(xs)
    c = train_cql(ds, car, cfg.replace(seed=4)).algo.predict(xs)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
