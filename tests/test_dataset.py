import json

import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn.data import Dataset
from contractlearn.errors import InputError
from contractlearn.systems import Car


def _toy(episodes=3, t=5, n=4, m=2, seed=0):
    rng = np.random.default_rng(seed)
    return Dataset.from_episodes(rng.normal(size=(episodes, t + 1, n)), rng.normal(size=(episodes, t, m)), system_name="car")


def test_npz_round_trip_is_exact(tmp_path):
    ds = _toy()
    ds.save(tmp_path)
    back = Dataset.load(tmp_path / "dataset.npz")
    for k in ("states", "controls", "next_states", "episode_ids"):
        assert np.array_equal(getattr(ds, k), getattr(back, k))
    assert back.system_name == "car"
    assert json.loads((tmp_path / "dataset.json").read_text())["episodes"] == 3


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def _fields(ds):
    return {k: getattr(ds, k) for k in ("states", "controls", "next_states", "episode_ids")}


@pytest.mark.parametrize(
    "mutate, field, words",
    [
        (lambda f: f.pop("controls"), "controls", "missing"),
        (lambda f: f.update(states=f["states"][:, :, None]), "states", "2-D"),
        (lambda f: f.update(controls=f["controls"][:-1]), "controls", "rows"),
        (lambda f: f["states"].__setitem__((2, 1), np.nan), "states", "non-finite"),
        (lambda f: f.update(episode_ids=f["episode_ids"].astype(float)), "episode_ids", "integers"),
        (lambda f: f.update(episode_ids=np.array([0, 0, 1, 1, 0] + [2] * 10)), "episode_ids", "contiguous"),
        (lambda f: f["next_states"].__setitem__((0, 0), 99.0), "next_states", "does not continue"),
        (lambda f: f.update(states=np.array(["a"] * 15)), "states", "numeric"),
    ],
)
def test_malformed_datasets_give_specific_errors(tmp_path, mutate, field, words):
    f = _fields(_toy())
    mutate(f)
    path = _write(tmp_path / "bad.npz", **f)
    with pytest.raises(InputError) as err:
        Dataset.load(path)
    assert err.value.field == field and words in str(err.value) and "bad.npz" in str(err.value)


def test_pickled_objects_are_refused(tmp_path):
    f = _fields(_toy())
    f["controls"] = np.array([object()] * 15, dtype=object)
    path = tmp_path / "obj.npz"
    np.savez(path, **f)
    with pytest.raises(InputError, match="pickled data is never loaded"):
        Dataset.load(path)


def test_not_an_archive_and_wrong_dimension(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable"):
        Dataset.load(tmp_path / "junk.npz")
    path = _write(tmp_path / "dim.npz", **_fields(_toy(n=3)))
    with pytest.raises(InputError, match="n = 4"):
        Dataset.load(path, system=Car())


def test_out_of_box_states_are_reported():
    ds = _toy()
    ds = Dataset(ds.states * 10, ds.controls, ds.next_states * 10, ds.episode_ids)
    rep = ds.box_report(Car())
    assert rep["states"]["outside"] > 0 and "worst_value" in rep["states"]


def test_cli_bad_file_exits_nonzero_without_traceback(tmp_path, capsys):
    import subprocess
    import sys
    (tmp_path / "junk.npz").write_bytes(b"x")
    proc = subprocess.run([sys.executable, "-m", "contractlearn.cli", "fit-dynamics", "--data", str(tmp_path / "junk.npz"),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "junk.npz" in proc.stderr


def test_split_is_by_episode():
    ds = _toy(episodes=10)
    tr, va, te = ds.split(seed=1)
    ids = [set(np.unique(d.episode_ids)) for d in (tr, va, te)]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    assert sum(len(i) for i in ids) == 10


def test_a_bootstrap_of_episodes_draws_other_episodes_per_seed_and_keeps_copies_in_one_split(tmp_path):
    """--seeds K --data: each seed's replicate trains on its own bootstrap of the given episodes. Two seeds
    draw different episodes; every drawn episode is a whole original one; copies of one episode never
    straddle the train/held-out split; and without a bootstrap the split is as it always was."""
    ds = _toy(episodes=40, t=4)
    originals = [x for x, _ in ds.episodes()]
    draws = {s: ds.bootstrap_episodes(s) for s in (0, 1)}
    assert draws[0].info["episode_origin"] != draws[1].info["episode_origin"]
    for s, b in draws.items():
        origin = b.info["episode_origin"]
        assert b.num_episodes == 40 and len(set(origin)) < 40  # with replacement: some drawn twice
        for x, o in zip((x for x, _ in b.episodes()), origin):
            np.testing.assert_array_equal(x, originals[o])
        parts = [set(p.info["episode_origin"]) for p in b.split(seed=3)]
        assert not (parts[0] & parts[1]) and not (parts[0] & parts[2]) and not (parts[1] & parts[2])
        assert sum(p.num_episodes for p in b.split(seed=3)) == 40
    # the same seed draws the same bootstrap, and its card survives a save
    assert ds.bootstrap_episodes(0).info == draws[0].info
    draws[0].save(tmp_path)
    assert Dataset.load(tmp_path / "dataset.npz").info["episode_origin"] == draws[0].info["episode_origin"]
    # no bootstrap: the split permutes the 40 episodes as before
    order = np.random.default_rng(3).permutation(40)
    train = ds.split(seed=3)[0]
    np.testing.assert_array_equal(train.states, ds.select_episodes(np.sort(order[:28])).states)
