"""Bring your own robot: custom systems, CSV, dataset-only mode, Gymnasium, export, the tutorial."""

import csv
import importlib.util
import json
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

import contractlearn  # noqa: F401
from contractlearn.cli import app
from contractlearn.data import Dataset
from contractlearn.errors import InputError
from contractlearn.reference import infer_reference
from contractlearn.systems import DataSystem, SystemSpecError, make_system

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

ROBOTS = '''
import jax.numpy as jnp
import numpy as np
from contractlearn.systems import define_system

BOXES = dict(state_box=([-2.0, -2.0], [2.0, 2.0]), control_box=([-1.0], [1.0]), x_ref=[0.0, 0.0])

def f(x, u):
    return jnp.stack([x[1], u[0] - 0.5 * x[1]])

def arm():
    return define_system("arm", f, **BOXES)

def wrong_shape():
    return define_system("w", lambda x, u: x[:1], **BOXES)

def numpy_inside():
    return define_system("np", lambda x, u: np.array([float(x[0]), 0.0]), **BOXES)

def raises():
    return define_system("r", lambda x, u: x @ jnp.ones((3, 3)), **BOXES)

not_a_system = 3
'''


@pytest.fixture()
def robots(tmp_path, monkeypatch):
    (tmp_path / "robots.py").write_text(ROBOTS)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("robots", None)
    return tmp_path / "robots.py"


def test_custom_system_by_import_path_and_file(robots):
    arm = make_system("robots:arm")
    x, u = jnp.asarray([0.5, -0.2]), jnp.asarray([0.3])
    # one RK4 step of a linear system equals the 4th-order Taylor polynomial of exp(A dt)
    A, B, dt = np.array([[0.0, 1.0], [0.0, -0.5]]), np.array([0.0, 1.0]), 0.1
    M = sum(np.linalg.matrix_power(A * dt, k) / np.math.factorial(k) for k in range(5)) if hasattr(np, "math") else None
    import math
    M = sum(np.linalg.matrix_power(A * dt, k) / math.factorial(k) for k in range(5))
    N = sum(np.linalg.matrix_power(A * dt, k) / math.factorial(k + 1) for k in range(4)) * dt
    np.testing.assert_allclose(arm.step(x, u), M @ np.asarray(x) + N @ B * 0.3, atol=1e-12)
    by_file = make_system(f"{robots}:arm")
    np.testing.assert_allclose(by_file.step(x, u), arm.step(x, u), atol=0)


@pytest.mark.parametrize("spec, message", [
    ("robots:wrong_shape", r"must return shape \(2,\), the state's; it returned \(1,\)"),
    ("robots:numpy_inside", "cannot be traced by JAX, so it is not differentiable"),
    ("robots:raises", "fails on x of shape"),
    ("robots:missing", "has no attribute 'missing'"),
    ("robots:not_a_system", "expected a contractlearn AbstractSystem, got int"),
    ("no_such_module_xyz:arm", "cannot import 'no_such_module_xyz'"),
    ("nowhere/robots.py:arm", "not found"),
    ("unicycle", "unknown system 'unicycle'"),
])
def test_bad_system_specs_give_their_specific_error(robots, spec, message):
    with pytest.raises(SystemSpecError, match=message):
        make_system(spec)
    result = runner.invoke(app, ["data", "--system", spec, "--episodes", "1", "--out", str(robots.parent / "o")])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert not (robots.parent / "o").exists()


def _independent_csv(path: Path, episodes=24, steps=40, seed=1):
    """A damped pendulum under a noisy PD law, simulated here by explicit Euler sub-steps (not by us)."""
    rng = np.random.default_rng(seed)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["episode", "t", "x_theta", "x_omega", "u_torque", "comment"])
        for e in range(episodes):
            x = rng.uniform([-1.2, -1.0], [1.2, 1.0])
            for t in range(steps + 1):
                u = float(np.clip(-2.0 * x[0] - x[1] + 0.3 * rng.normal(), -2.0, 2.0))
                w.writerow([e, f"{0.1 * t:.6f}", x[0], x[1], u if t < steps else "", "ignored"])
                for _ in range(10):
                    x = x + 0.01 * np.array([x[1], -np.sin(x[0]) - 0.2 * x[1] + u])


def test_csv_reader_and_round_trip(tmp_path):
    _independent_csv(tmp_path / "p.csv", episodes=3, steps=5)
    ds = Dataset.load(tmp_path / "p.csv")
    assert (ds.num_episodes, len(ds), ds.n, ds.m) == (3, 15, 2, 1)
    assert ds.info["dt"] == 0.1
    ds.to_csv(tmp_path / "q.csv")
    again = Dataset.load(tmp_path / "q.csv")
    for k in ("states", "controls", "next_states", "episode_ids"):
        np.testing.assert_array_equal(getattr(again, k), getattr(ds, k))


@pytest.mark.parametrize("edit, field, message", [
    (lambda rows: [r[1:] for r in rows], "episode", "missing column"),
    (lambda rows: [[c for i, c in enumerate(r) if i != 4] for r in rows], "u_*", "no input columns"),
    (lambda rows: rows[:1] + [rows[1][:3] + ["abc"] + rows[1][4:]] + rows[2:], "x_omega", "row 2: expected a number, got 'abc'"),
    (lambda rows: rows[:1] + [rows[1][:4] + [""] + rows[1][5:]] + rows[2:], "u_torque", "empty or non-finite input"),
    (lambda rows: rows[:2] + [rows[2][:1] + ["0.0"] + rows[2][2:]] + rows[3:], "t", "does not increase"),
    (lambda rows: rows[:1] + [["1"] + rows[1][1:]] + rows[2:], "episode", "split into several blocks"),
    (lambda rows: rows[:2] + [rows[2][:3]] + rows[3:], None, "has 3 cells"),
])
def test_bad_csv_names_file_field_and_row(tmp_path, edit, field, message):
    _independent_csv(tmp_path / "p.csv", episodes=2, steps=4)
    rows = list(csv.reader(open(tmp_path / "p.csv")))
    with open(tmp_path / "bad.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(edit(rows))
    with pytest.raises(InputError, match=message) as info:
        Dataset.load(tmp_path / "bad.csv")
    assert info.value.field == field and str(tmp_path / "bad.csv") in str(info.value)


def test_dataset_only_mode_on_an_independent_csv(tmp_path):
    """The whole pipeline from a CSV we did not generate: no true dynamics anywhere."""
    _dataset_only_study(tmp_path)


@pytest.mark.slow  # certify needs no true dynamics either way; its verdicts are test_certify.py's
def test_certify_runs_on_a_dataset_only_study(tmp_path):
    out = _dataset_only_study(tmp_path)
    cert = runner.invoke(app, ["certify", "--run", str(out / "pend"), "--quick", "--policy", "contraction"])
    assert cert.exit_code == 0, cert.output
    c = json.loads((out / "pend" / "certificate.json").read_text())["contraction"]
    _check_verdict_matches_its_numbers(c)


def _dataset_only_study(tmp_path):
    _independent_csv(tmp_path / "pend.csv")
    out = tmp_path / "study"
    # one policy: the baselines on a data view are run by test_study.py (CQL) and test_data_view.py
    # (MPC), and the other policies differ from this one in their objective only
    result = runner.invoke(app, ["reproduce", "--data", str(tmp_path / "pend.csv"), "--smoke", "--out", str(out),
                                 "--methods", "contraction", "--baselines", ""])
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["has_true_dynamics"] is False
    assert doc["evaluated_on"].startswith("learned model 0")
    assert set(doc["methods"]) == {"contraction"}
    n_held = sum(1 for _ in Dataset.load(out / "pend" / "data" / "dataset.npz").split()[1].episodes()) + \
        sum(1 for _ in Dataset.load(out / "pend" / "data" / "dataset.npz").split()[2].episodes())
    assert doc["methods"]["contraction"]["n_starts"] == n_held
    report = (out / "report.md").read_text()
    assert "What this study cannot check" in report and "on the learned model, not on the robot" in report
    # not one of the paper's systems, so L_tr is each rollout's mean error unless asked otherwise
    policy = json.loads((out / "pend" / "policy_contraction_0" / "policy.json").read_text())
    assert policy["config"]["tracking"] == "mean"
    assert "by its mean error over the k steps" in report
    # the inferred boxes hold the data, and x_r is where the episodes end, checked against them
    card = json.loads((out / "pend" / "system.json").read_text())["card"]
    ds = Dataset.load(tmp_path / "pend.csv")
    assert np.all(ds.states >= np.asarray(card["state_box"]["low"])) and np.all(ds.states <= np.asarray(card["state_box"]["high"]))
    check = infer_reference(ds)
    assert check.passed
    np.testing.assert_allclose(card["x_ref"], check.x_ref, atol=1e-12)
    assert "Reference inferred from the data" in report and f"{check.episodes_near} of 24 episodes" in report
    # no true dynamics: u_r is the learned model's, with nothing true to compare it with
    assert np.isfinite(doc["equilibrium"]["residual"]) and doc["equilibrium"]["u_ref_true"] is None
    return out


def _check_verdict_matches_its_numbers(cert):
    """The contraction verdict says what the exact rates say: contracting only where rho < 1 at every
    checked point, data and uniform samples of X alike."""
    fractions = [cert["contraction"][k]["rho_lt_1_fraction"] for k in ("data", "uniform_X")]
    verdict = cert["verdict"]["contraction_of_learned_closed_loop"]
    if min(fractions) == 1.0:
        assert verdict.startswith("contracting at every checked point"), verdict
    else:
        assert verdict.startswith("NOT contracting"), verdict
        assert f"{1 - fractions[0]:.1%} of data points" in verdict


def test_data_system_card_errors(tmp_path):
    with pytest.raises(InputError, match="state_box"):
        DataSystem.from_card({"control_box": {"low": [0], "high": [1]}, "x_ref": [0]})
    with pytest.raises(InputError, match="x_ref.*expected 2 numbers"):
        DataSystem.from_card({"state_box": {"low": [0, 0], "high": [1, 1]}, "control_box": {"low": [0], "high": [1]},
                              "x_ref": [0, 0, 0]})
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(InputError, match="not a readable JSON system card"):
        make_system(str(tmp_path / "bad.json"))


def test_gymnasium_environments_pass_check_env(robots):
    gym = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    import contractlearn.envs  # noqa: F401  (registers the environments)

    for env_id, kw in (("contractlearn/Car-v0", {}), ("contractlearn/Drone-v0", {}),
                       ("contractlearn/DoublePendulum-v0", {}), ("contractlearn/Custom-v0", {"system": "robots:arm"})):
        env = gym.make(env_id, **kw)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # advice only: unbounded observations, actions in physical units
            check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=5)
        obs2, _ = env.reset(seed=5)
        np.testing.assert_array_equal(obs, obs2)
        system = env.unwrapped.system
        assert np.all(obs >= np.asarray(system.initial_box.low)) and np.all(obs <= np.asarray(system.initial_box.high))
        u = env.action_space.sample()
        x1, reward, terminated, truncated, _ = env.step(u)
        np.testing.assert_allclose(x1, system.step(jnp.asarray(obs), jnp.asarray(u)), atol=1e-12)
        assert reward == pytest.approx(-np.linalg.norm(x1 - np.asarray(system.x_ref)))
        steps = 1
        while not truncated:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            steps += 1
        assert steps == system.horizon and not terminated


def test_a_policy_runs_in_its_environment_and_exports_to_numpy(tmp_path):
    gym = pytest.importorskip("gymnasium")
    from types import SimpleNamespace

    from contractlearn.envs import policy_actor
    from contractlearn.export import as_float64, export_numpy, runtime
    from contractlearn.policy import ContractionMetric, Policy

    system = make_system("car")
    # the networks as training leaves them (a policy and its metric); their weights change nothing here,
    # and training them is tested in test_contraction.py
    res = SimpleNamespace(policy=Policy(system, key=jax.random.PRNGKey(0)),
                          metric=ContractionMetric(system, key=jax.random.PRNGKey(1)))
    env = gym.make("contractlearn/Car-v0")
    act = policy_actor(res.policy)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        u = act(obs)
        assert env.action_space.contains(u)
        obs, *_ = env.step(u)

    export_numpy(res.policy, tmp_path / "exp", res.metric)
    spec = importlib.util.spec_from_file_location("policy_numpy", tmp_path / "exp" / "policy_numpy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert "jax" not in (tmp_path / "exp" / "policy_numpy.py").read_text().replace("JAX", "")
    exported = mod.load(tmp_path / "exp" / "policy.npz")
    X = np.asarray(system.state_box.sample(jax.random.PRNGKey(3), 2048))
    ref = np.asarray(jax.vmap(as_float64(res.policy))(X))
    from contractlearn.controllers import PolicyController
    np.testing.assert_array_equal(np.asarray(PolicyController(res.policy).act(None, jnp.asarray(X))[0]), ref)
    assert np.max(np.abs(exported(X) - ref)) < 1e-6
    assert np.max(np.abs(exported(X[7]) - ref[7])) < 1e-6
    theta = np.asarray(jax.vmap(as_float64(res.metric))(X))
    assert np.max(np.abs(exported.metric(X) - theta)) < 1e-6
    # the trained float32 policy agrees up to float32 rounding
    assert np.max(np.abs(exported(X) - np.asarray(jax.vmap(res.policy)(X)))) < 1e-4
    with np.load(tmp_path / "exp" / "policy.npz", allow_pickle=False) as f:
        assert all(f[k].dtype != object for k in f.files)
    assert runtime.FORMAT in json.dumps(json.loads(str(np.load(tmp_path / "exp" / "policy.npz")["header"])))


@pytest.mark.slow  # a smoke study of the tutorial's system (about 80 s); the same stages run in the CSV test above
def test_tutorial_runs_at_smoke_size_and_its_system_fits_in_30_lines():
    path = ROOT / "examples" / "cartpole.py"
    lines = path.read_text().splitlines()
    start = next(i for i, l in enumerate(lines) if "---- the system" in l)
    end = next(i for i, l in enumerate(lines) if i > start and l.startswith("# ----"))
    assert end - start - 1 <= 30
    spec = importlib.util.spec_from_file_location("cartpole_tutorial", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(smoke=True)
    assert out["summary"]["n_starts"] == 16
    _check_verdict_matches_its_numbers(out["certificate"])
    # the same system by its file path
    assert make_system(f"{path}:cartpole").n == 4


def test_api_reference_is_current():
    import subprocess

    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "api_docs.py"), "--check"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_file_specs_are_recorded_absolute(tmp_path, monkeypatch):
    from contractlearn.systems.custom import portable_spec

    monkeypatch.chdir(ROOT)
    spec = portable_spec("examples/cartpole.py:cartpole")
    assert spec == f"{ROOT / 'examples' / 'cartpole.py'}:cartpole"
    monkeypatch.chdir(tmp_path)  # a run folder's spec still loads from elsewhere
    assert make_system(spec).name == "cartpole"
    assert portable_spec("car") == "car" and portable_spec("pkg.mod:arm") == "pkg.mod:arm" and portable_spec(None) is None


def _csv_at(path: Path, dt: float, episodes: int = 6, steps: int = 29) -> Path:
    """A damped double integrator logged every ``dt`` seconds: ``steps`` transitions per episode, ending near 0."""
    rng = np.random.default_rng(0)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["episode", "t", "x_p", "x_v", "u_a"])
        for e in range(episodes):
            x = rng.uniform(-1, 1, 2)
            for t in range(steps + 1):
                u = float(-2.0 * x[0] - 1.5 * x[1]) if t < steps else ""
                w.writerow([e, f"{t * dt:.4f}", x[0], x[1], u])
                if t < steps:
                    x = x + dt * np.array([x[1], u])
    return path


def test_a_dt_002_csv_runs_at_its_own_dt_with_and_without_a_card_and_the_log_says_where_fields_came_from(tmp_path):
    from contractlearn.data.resolve import open_dataset

    data = _csv_at(tmp_path / "logs.csv", dt=0.02)
    card = tmp_path / "card.json"
    card.write_text(json.dumps({"state_box": {"low": [-2, -3], "high": [2, 3]},
                                "control_box": {"low": [-6], "high": [6]}, "x_ref": [0, 0]}))
    bare = open_dataset(data, None, make_system, accept_reference=True)
    carded = open_dataset(data, str(card), make_system)
    firsts = np.stack([x[0] for x, _ in bare.dataset.episodes()])
    for checked in (bare, carded):
        s = checked.system
        assert (s.dt, s.horizon, s.name) == (0.02, 29, "logs")
        np.testing.assert_allclose(s.initial_box.low, firsts.min(0))
        np.testing.assert_allclose(s.initial_box.high, firsts.max(0))
    note = " ".join(carded.notes)
    assert "state_box, control_box and x_ref from the card" in note
    assert "dt 0.02 from the median step of the data's time column" in note
    assert "horizon 29 from the median episode length" in note and "name logs from the data's file name" in note
    assert "defaults: u_ref the centre of U" in note
    # what the card gives, it keeps
    card.write_text(json.dumps({**json.loads(card.read_text()), "dt": 0.05, "name": "arm"}))
    own = open_dataset(data, str(card), make_system)
    assert (own.system.dt, own.system.name) == (0.05, "arm") and "name, dt from the card" in " ".join(own.notes)
    # a card without data: X0 is the middle half of X, as define_system's default
    alone = make_system(str(card))
    np.testing.assert_allclose(alone.initial_box.high, [1.0, 1.5])
