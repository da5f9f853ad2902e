"""Minari (HDF5) interchange: exact round trips, the card, CLI conversion and bad files."""

import json

import numpy as np
import pytest

pytest.importorskip("minari")

import contractlearn  # noqa: F401
from contractlearn.cli import app
from contractlearn.data import Dataset
from contractlearn.errors import InputError
from contractlearn.systems import Car

FIELDS = ("states", "controls", "next_states", "episode_ids")


def _car_like(episodes=4, t=7, seed=0):
    rng = np.random.default_rng(seed)
    car = Car()
    lo, hi = np.asarray(car.state_box.low), np.asarray(car.state_box.high)
    x = lo + (hi - lo) * rng.uniform(size=(episodes, t + 1, car.n))
    u = rng.uniform(-1, 1, size=(episodes, t, car.m)) * np.asarray(car.control_box.high)
    ds = Dataset.from_episodes(x, u, system_name="car", info={"seed": 3, "reached_fraction": 0.75})
    # Labels that are neither 0-based nor consecutive must survive too.
    ids = np.repeat(np.array([7, 2, 40, 5, 11, 12])[:episodes], t)
    return Dataset(ds.states, ds.controls, ds.next_states, ids, system_name="car", info=ds.info), car


def test_minari_round_trip_is_exact(tmp_path):
    ds, car = _car_like()
    ds.to_minari(tmp_path / "m", system=car)
    assert (tmp_path / "m" / "data" / "main_data.hdf5").exists()
    back = Dataset.load(tmp_path / "m", system=car)
    for k in FIELDS:
        a, b = getattr(ds, k), getattr(back, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k
    assert back.system_name == "car" and back.info == ds.info
    # And on through npz: the two formats agree bit for bit.
    back.save(tmp_path / "npz")
    again = Dataset.load(tmp_path / "npz")
    assert all(np.array_equal(getattr(ds, k), getattr(again, k)) for k in FIELDS)


def test_minari_rewards_and_episode_ends(tmp_path):
    import minari

    ds, car = _car_like(episodes=2, t=5)
    ds.to_minari(tmp_path / "m", system=car, dataset_id="car-test-v0")
    md = minari.MinariDataset(tmp_path / "m" / "data")
    assert md.total_episodes == 2 and md.total_steps == 10
    ep = next(md.iterate_episodes())
    x = ep.observations
    np.testing.assert_allclose(ep.rewards, -np.linalg.norm(x[1:] - np.asarray(car.x_ref), axis=1))
    assert not ep.terminations.any() and ep.truncations[-1] and not ep.truncations[:-1].any()
    assert md.action_space.contains(ep.actions[0])


def test_export_refuses_a_nonempty_folder_and_leaves_it_alone(tmp_path):
    ds, car = _car_like()
    out = tmp_path / "m"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    with pytest.raises(InputError, match="not empty"):
        ds.to_minari(out, system=car)
    assert (out / "keep.txt").read_text() == "precious"
    assert [p.name for p in tmp_path.iterdir()] == ["m"]  # no staging folder left behind


def test_corrupt_minari_file_gives_clear_error(tmp_path):
    ds, car = _car_like()
    ds.to_minari(tmp_path / "m", system=car)
    (tmp_path / "m" / "data" / "main_data.hdf5").write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError, match="not a readable Minari dataset"):
        Dataset.load(tmp_path / "m")


def test_minari_dimension_mismatch_names_the_field(tmp_path):
    ds, car = _car_like()
    ds.to_minari(tmp_path / "m")
    from contractlearn.systems import Drone

    with pytest.raises(InputError) as err:
        Dataset.load(tmp_path / "m", system=Drone())
    assert err.value.field == "states" and "n = 10" in str(err.value)


def test_cli_convert_both_ways(tmp_path):
    from typer.testing import CliRunner

    ds, car = _car_like()
    ds.save(tmp_path / "npz")
    runner = CliRunner()
    r = runner.invoke(app, ["convert", "--data", str(tmp_path / "npz"), "--out", str(tmp_path / "m"), "--to", "minari"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["convert", "--data", str(tmp_path / "m"), "--out", str(tmp_path / "npz2"), "--to", "npz"])
    assert r.exit_code == 0, r.output
    back = Dataset.load(tmp_path / "npz2")
    assert all(np.array_equal(getattr(ds, k), getattr(back, k)) for k in FIELDS)
    assert json.loads((tmp_path / "npz2" / "dataset.json").read_text())["seed"] == 3
