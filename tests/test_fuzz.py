"""Property-based fuzzing of every file reader and the CLI options.

Each bad input must give a clear error (InputError, CheckpointError or a usage error) and a non-zero
exit, never a traceback or a hang; a valid input is never rejected. The number of generated cases is
fixed (``max_examples`` below: 1400 generated cases, plus 30 seeded Minari corruptions) so that CI time
is bounded (about 20 s here).
"""

import json
import string
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import contractlearn  # noqa: F401
from contractlearn.cli import app
from contractlearn.contraction import PolicyConfig
from contractlearn.data import Dataset
from contractlearn.dynamics import DynamicsConfig, LearnedDynamics
from contractlearn.errors import CheckpointError, ContractLearnError, InputError
from contractlearn.evaluation import Criterion
from contractlearn.study import StudyConfig

def fast(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
FIELDS = ("states", "controls", "next_states", "episode_ids")


# hypothesis runs many examples per test, and a function-scoped tmp_path is shared by all of them:
# each example gets a fresh folder under one root, removed when the module is done
_ROOT = tempfile.TemporaryDirectory(prefix="fuzz")


@pytest.fixture(scope="module", autouse=True)
def _remove_fuzz_folders():
    yield
    _ROOT.cleanup()


def _tmp() -> Path:
    return Path(tempfile.mkdtemp(dir=_ROOT.name))


# --- datasets -----------------------------------------------------------------------------------
@st.composite
def episodes(draw):
    e, t = draw(st.integers(1, 4)), draw(st.integers(1, 5))
    n, m = draw(st.integers(1, 4)), draw(st.integers(1, 3))
    finite = st.floats(-1e6, 1e6, allow_nan=False)
    xs = np.asarray(draw(st.lists(finite, min_size=e * (t + 1) * n, max_size=e * (t + 1) * n))).reshape(e, t + 1, n)
    us = np.asarray(draw(st.lists(finite, min_size=e * t * m, max_size=e * t * m))).reshape(e, t, m)
    return Dataset.from_episodes(xs, us)


@fast(100)
@given(episodes())
def test_valid_datasets_are_never_rejected(ds):
    folder = _tmp()
    ds.save(folder)
    again = Dataset.load(folder / "dataset.npz")
    ds.to_csv(folder / "d.csv")
    from_csv = Dataset.load(folder / "d.csv")
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(again, k), getattr(ds, k))
        np.testing.assert_array_equal(getattr(from_csv, k), getattr(ds, k))


arrays = st.one_of(
    st.builds(lambda shape, dt: np.zeros(shape, dt), st.lists(st.integers(0, 3), max_size=3).map(tuple),
              st.sampled_from([np.float64, np.float32, np.int64, np.bool_, np.complex128, "<U2"])),
    st.just(np.array([np.nan, 1.0])[None].repeat(3, 0)),
    st.just(np.array([1, "a"], dtype=object)),
)


@fast(200)
@given(st.data())
def test_malformed_npz_gives_input_error(data):
    base = Dataset.from_episodes(np.zeros((3, 4, 2)), np.zeros((3, 3, 1)))
    fields = {k: getattr(base, k) for k in FIELDS}
    for k in data.draw(st.sets(st.sampled_from(FIELDS), min_size=1)):
        choice = data.draw(st.sampled_from(["drop", "replace"]))
        if choice == "drop":
            del fields[k]
        else:
            fields[k] = data.draw(arrays)
    folder = _tmp()
    np.savez(folder / "dataset.npz", **fields)
    try:
        ds = Dataset.load(folder / "dataset.npz")
    except InputError as exc:
        assert str(folder / "dataset.npz") in str(exc)
    else:  # accepted only if it is a valid data set
        assert len(ds) > 0 and np.isfinite(ds.states).all() and ds.states.shape[0] == ds.controls.shape[0]


@fast(150)
@given(st.binary(max_size=400), st.sampled_from(["dataset.npz", "d.csv", "card.json"]))
def test_random_bytes_give_input_error(blob, name):
    folder = _tmp()
    (folder / name).write_bytes(blob)
    with pytest.raises(InputError):
        if name == "card.json":
            contractlearn.load_system(str(folder / name))
        else:
            Dataset.load(folder / name)


@fast(200)
@given(st.data())
def test_mutated_csv_is_read_or_refused_clearly(data):
    ds = Dataset.from_episodes(np.arange(3 * 4 * 2, dtype=float).reshape(3, 4, 2), np.ones((3, 3, 1)))
    folder = _tmp()
    ds.to_csv(folder / "d.csv")
    text = (folder / "d.csv").read_text()
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(text)))
        op = data.draw(st.sampled_from(["delete", "insert", "line"]))
        if op == "delete":
            text = text[:i] + text[i + 1:]
        elif op == "insert":
            text = text[:i] + data.draw(st.sampled_from(list(",\n\"x;e-.9 ") + ["nan", "inf", ",,"])) + text[i:]
        else:
            lines = text.splitlines()
            j = data.draw(st.integers(0, len(lines) - 1))
            text = "\n".join(lines[:j] + lines[j + 1:])
    (folder / "d.csv").write_text(text)
    try:
        got = Dataset.load(folder / "d.csv")
    except InputError as exc:
        assert str(folder / "d.csv") in str(exc)
    else:
        assert len(got) > 0 and np.isfinite(got.states).all()


def test_corrupted_minari_files_give_input_error():
    pytest.importorskip("minari")
    ds = Dataset.from_episodes(np.zeros((3, 4, 4)), np.zeros((3, 3, 2)))
    folder = _tmp()
    ds.to_minari(folder / "m", system=contractlearn.load_system("car"))
    h5 = next((folder / "m").rglob("main_data.hdf5"))
    meta = next((folder / "m").rglob("metadata.json"))
    original, original_meta = h5.read_bytes(), meta.read_bytes()
    rng = np.random.default_rng(0)
    cases = 0
    for trial in range(30):  # 30 cases: truncations, byte flips, and broken metadata
        blob = bytearray(original)
        if trial < 10:
            blob = blob[: int(rng.integers(0, len(blob)))]
        elif trial < 25:
            for i in rng.integers(0, len(blob), 16):
                blob[i] ^= 0xFF
        h5.write_bytes(bytes(blob))
        meta.write_bytes(original_meta if trial < 25 else original_meta[: int(rng.integers(0, len(original_meta)))])
        try:
            got = Dataset.load(folder / "m")
        except InputError:
            cases += 1
        else:  # a flip in unused padding may leave the data intact; then it must be the original
            np.testing.assert_array_equal(got.states, ds.states)
    assert cases >= 10


# --- checkpoints ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def saved_model():
    folder = _tmp()
    model = LearnedDynamics(2, 1, width=8, depth=1, key=jax.random.PRNGKey(0))
    model.save(folder / "model")
    return folder


@fast(150)
@given(st.data())
def test_corrupted_checkpoints_give_checkpoint_error(saved_model, data):
    folder = _tmp()
    blob = bytearray((saved_model / "model.eqx").read_bytes())
    header = json.loads((saved_model / "model.json").read_text())
    what = data.draw(st.sampled_from(["truncate", "flip", "header_field", "header_bytes"]))
    if what == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    elif what == "flip":
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i] ^= data.draw(st.integers(1, 255))
    elif what == "header_field":
        key = data.draw(st.sampled_from(sorted(header)))
        header[key] = data.draw(st.one_of(st.none(), st.integers(-5, 5), st.text(max_size=5), st.lists(st.integers(), max_size=2)))
    (folder / "model.eqx").write_bytes(bytes(blob))
    text = json.dumps(header)
    if what == "header_bytes":
        text = text[: data.draw(st.integers(0, len(text) - 1))]
    (folder / "model.json").write_text(text)
    try:
        LearnedDynamics.load(folder / "model", n=2, m=1)
    except CheckpointError:
        pass
    else:  # only a header edit that changed nothing that matters may load
        assert what == "header_field"


# --- configs ---------------------------------------------------------------------------------------
json_values = st.recursive(st.none() | st.booleans() | st.integers(-10, 10) | st.floats(allow_nan=True) | st.text(max_size=4),
                           lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3), max_leaves=5)


@fast(200)
@given(st.sampled_from([PolicyConfig, DynamicsConfig, StudyConfig, Criterion]), st.data())
def test_configs_from_json_accept_valid_and_refuse_invalid(cls, data):
    valid = cls().to_json()
    assert cls.from_json(json.loads(json.dumps(valid))) == cls()  # a valid file is never rejected
    doc = dict(valid)
    key = data.draw(st.sampled_from(sorted(doc) + ["not_a_field"]))
    doc[key] = data.draw(json_values)
    try:
        cfg = cls.from_json(doc)
    except InputError as exc:
        assert exc.field is not None
    else:
        assert cls.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg


# --- the command line -----------------------------------------------------------------------------
runner = CliRunner()
junk = st.text(alphabet=string.printable.replace("\x0b", "").replace("\x0c", ""), max_size=12)
COMMANDS = {
    "data": ["--system", "--episodes", "--seed", "--out"],
    "convert": ["--data", "--out", "--to", "--system", "--dataset-id"],
    "fit-dynamics": ["--data", "--out", "--system", "--family", "--steps", "--checkpoint-every", "--seed"],
    "train": ["--method", "--loss", "--dynamics", "--data", "--out", "--system", "--steps", "--checkpoint-every", "--seed",
              "--verifier-every", "--verifier-boxes"],
    "certify": ["--run", "--policy", "--seed"],
    "export": ["--run", "--policy", "--format", "--out", "--system"],
    "reproduce": ["--system", "--data", "--out", "--baselines", "--seed"],
}


@fast(400)
@given(st.sampled_from(sorted(COMMANDS)), st.data())
def test_cli_options_never_give_a_traceback(command, data):
    folder = _tmp()
    missing = str(folder / "missing")
    # every path points nowhere, so that no fuzzed value can start real work
    base = {"--data": missing, "--out": str(folder / "out"), "--run": missing, "--dynamics": missing,
            "--system": "car", "--episodes": "not-a-number"}
    args = [command]
    option = data.draw(st.sampled_from(COMMANDS[command]))
    value = data.draw(junk)
    if command == "data" and option in ("--episodes", "--seed"):
        try:
            int(value)
        except ValueError:
            pass
        else:
            assume(False)  # a valid count would start real iLQR work (data has no input file to be missing)
    for opt in COMMANDS[command]:
        if opt == option:
            args += [opt, value]
        elif opt in base:
            args += [opt, base[opt]]
    result = runner.invoke(app, args)
    assert result.exit_code != 0, (args, result.output)
    assert result.exception is None or isinstance(result.exception, (SystemExit, ContractLearnError)), \
        (args, repr(result.exception))
    assert "Traceback" not in result.output
