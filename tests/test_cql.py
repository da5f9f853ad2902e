"""CQL baseline: the MDP built from our data, a short fit whose actions lie in U, safe loading, and
the message when the extra is missing."""

import json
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
    from contractlearn import offline_rl

    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # makes `import d3rlpy` raise ImportError
    with pytest.raises(MissingExtra) as err:
        offline_rl.train_offline(*_tiny())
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
    from contractlearn.offline_rl import to_mdp_dataset

    ds, car = _tiny(episodes=3, t=5)
    mdp = to_mdp_dataset(ds, car)
    assert len(mdp.episodes) == 3
    for ep, (x, u) in zip(mdp.episodes, ds.episodes()):
        np.testing.assert_allclose(ep.rewards[:, 0], -np.linalg.norm(x[1:] - np.asarray(car.x_ref), axis=1), rtol=1e-6)
        assert not ep.terminated  # a timeout at the horizon, never a terminal state
        np.testing.assert_allclose(ep.observations, x[:-1].astype(np.float32))


def test_short_fit_acts_inside_u_and_reloads_identically(tmp_path):
    import torch

    from contractlearn.offline_rl import (CQLConfig, OfflineController, load_offline, require_extra, save_offline,
                                          train_offline)

    require_extra()  # what every entry point calls first: it loads torch on one thread
    assert torch.get_num_threads() == 1
    ds, car = _tiny()
    cfg = CQLConfig(steps=200, batch_size=32, hidden=(32, 32), log_every=100)
    calls = []
    res = train_offline(ds, car, cfg, progress=lambda s, t, i: calls.append(s))
    assert calls == [100, 200]
    rng = np.random.default_rng(1)
    # states far outside X as well: the policy must still answer inside U
    xs = 3.0 * np.asarray(car.state_box.high) * rng.uniform(-1, 1, size=(64, car.n))
    ctrl = OfflineController(res.algo, car)
    u, _ = ctrl.act(ctrl.reset(xs), xs)
    lo, hi = np.asarray(car.control_box.low), np.asarray(car.control_box.high)
    assert ((u >= lo) & (u <= hi)).all()
    raw = res.algo.predict(xs.astype(np.float32))
    assert ((raw >= lo - 1e-5) & (raw <= hi + 1e-5)).all()  # in U by construction, before any clip
    save_offline(tmp_path / "cql", res.algo, car, cfg)
    again = load_offline(tmp_path / "cql", car)
    np.testing.assert_array_equal(again.predict(xs.astype(np.float32)), raw)


def test_tampered_model_file_is_refused(tmp_path):
    from contractlearn.offline_rl import CQLConfig, load_offline, save_offline, train_offline
    from contractlearn.systems import Drone

    ds, car = _tiny()
    cfg = CQLConfig(steps=2, batch_size=8, hidden=(8,))
    save_offline(tmp_path / "cql", train_offline(ds, car, cfg).algo, car, cfg)
    with open(tmp_path / "cql.pt", "ab") as f:
        f.write(b"tampered")
    with pytest.raises(CheckpointError, match="sha256|does not match"):
        load_offline(tmp_path / "cql", car)
    with pytest.raises(CheckpointError, match="n = 4, the system 10"):
        (tmp_path / "cql.pt").unlink()
        save_offline(tmp_path / "cql", train_offline(ds, car, cfg).algo, car, cfg)
        load_offline(tmp_path / "cql", Drone())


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
    from contractlearn.offline_rl import CQLConfig, load_offline, save_offline, train_offline

    ds, car = _tiny()
    cfg = CQLConfig(steps=2, batch_size=8, hidden=(8,), checkpoint_every=1)
    save_offline(tmp_path / "cql", train_offline(ds, car, cfg, checkpoint_dir=tmp_path).algo, car, cfg)
    marker = tmp_path / "marker"
    for weights, header in ((tmp_path / "cql.pt", tmp_path / "cql.json"),
                            (tmp_path / "cql_train.pt", tmp_path / "cql_train.json")):
        weights.write_bytes(pickle.dumps(_RunsCode(marker)))
        doc = json.loads(header.read_text())
        header.write_text(json.dumps({**doc, "sha256": file_sha256(weights)}))
    with pytest.raises(CheckpointError, match="weights-only"):
        load_offline(tmp_path / "cql", car)
    with pytest.raises(CheckpointError, match="weights-only"):
        train_offline(ds, car, cfg, checkpoint_dir=tmp_path)
    assert not marker.exists()


def test_same_seed_gives_the_same_cql_policy():
    from contractlearn.offline_rl import CQLConfig, train_offline

    ds, car = _tiny()
    cfg = CQLConfig(steps=20, batch_size=16, hidden=(16,), seed=3)
    xs = np.asarray(ds.states[:8], np.float32)
    a = train_offline(ds, car, cfg).algo.predict(xs)
    b = train_offline(ds, car, cfg).algo.predict(xs)
    c = train_offline(ds, car, cfg.replace(seed=4)).algo.predict(xs)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_behaviour_cloning_reproduces_a_linear_expert_on_a_linear_system(tmp_path):
    """Episodes of a double integrator under a linear expert u = -K x (inside U, never saturated): BC
    recovers the expert's law on held-out states of the same distribution, to a few percent of U, and
    its saved model reloads to the same actions."""
    import jax.numpy as jnp

    from contractlearn.offline_rl import BCConfig, OfflineController, load_offline, save_offline, train_offline
    from contractlearn.systems import define_system

    a, b = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]])
    k = np.array([[0.8, 1.2]])
    system = define_system("di", lambda x, u: jnp.asarray(a) @ x + jnp.asarray(b) @ u, discrete=True,
                           state_box=([-2.0, -2.0], [2.0, 2.0]), control_box=([-4.0], [4.0]), x_ref=[0.0, 0.0])
    rng = np.random.default_rng(0)
    x = np.zeros((60, 21, 2))
    x[:, 0] = rng.uniform(-1.0, 1.0, (60, 2))
    for t in range(20):
        x[:, t + 1] = x[:, t] @ a.T - x[:, t] @ k.T @ b.T
    u = -x[:, :-1] @ k.T
    ds = Dataset.from_episodes(x, u, system_name="di")
    cfg = BCConfig(steps=1500, batch_size=64, hidden=(64, 64), log_every=500)
    res = train_offline(ds, system, cfg)
    xs = rng.uniform(-1.0, 1.0, (256, 2))
    ctrl = OfflineController(res.algo, system)
    got, _ = ctrl.act(ctrl.reset(xs), xs)
    rms = float(np.sqrt(np.mean((got - (-xs @ k.T)) ** 2)))
    assert rms < 0.005 * 4.0, rms  # half a percent of U's half-width; the expert's actions span about +-2
    assert rms < 0.2 * float(np.std(-xs @ k.T))  # and far below the spread of what it must predict
    save_offline(tmp_path / "bc", res.algo, system, cfg)
    assert json.loads((tmp_path / "bc.json").read_text())["kind"] == "bc"
    np.testing.assert_array_equal(load_offline(tmp_path / "bc", system).predict(xs.astype(np.float32)),
                                  res.algo.predict(xs.astype(np.float32)))
