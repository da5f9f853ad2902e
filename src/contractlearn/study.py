"""The whole study behind ``contractlearn reproduce``: every stage cached by a hash of its inputs.

Stages per system: data (iLQR) -> dynamics (and, for the drone, the graded family) -> policies
(contraction with the paper's loss, the certifying ``rate`` variant, the contraction-free ablation)
and baselines (receding-horizon iLQR MPC on the learned model; CQL on the same data, when the ``cql``
extra is installed) -> evaluation on the true dynamics -> ``metrics.json``, ``report.md`` and ``figures/``.
A stage's folder holds ``stage.json`` written last; a rerun whose key matches loads the stage instead
of redoing it, and ``force`` redoes everything.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ._io import write_json, write_npz
from .config import FrozenConfig
from .contraction import PolicyConfig, closed_loop, contraction_rates, train_policy
from .controllers import PolicyController
from .data import Dataset
from .data.generate import ILQRDataConfig, generate_dataset
from .dynamics import DTYPE, DynamicsConfig, LearnedDynamics, family_configs, fit_dynamics
from .errors import InputError
from .evaluation import Criterion, evaluate
from .mpc import MPCConfig, MPCController
from .policy import load_policy, save_policy
from .scaling import StateScaling
from .systems import DoublePendulum, make_system
from .systems.custom import portable_spec

METHODS = {
    "contraction": PolicyConfig(method="contraction", loss="paper"),
    "contraction_rate": PolicyConfig(method="contraction", loss="rate"),
    "no_contraction": PolicyConfig(method="no-contraction"),
}


@dataclasses.dataclass(frozen=True)
class StudyConfig(FrozenConfig):
    episodes: int = 200
    #: iLQR iterations per data episode (the solver's default; fewer give rougher but still feedback-tracked data)
    data_max_iter: int = 100
    dynamics_steps: int = 3000
    policy_steps: int = 2000
    family_size: int = 5
    family_systems: tuple[str, ...] = ("drone",)
    n_starts: int = 256
    #: Baselines: "mpc" (on each learned model) and "cql" (needs the cql extra; skipped, with a note, without it).
    baselines: tuple[str, ...] = ("mpc", "cql")
    mpc: MPCConfig = MPCConfig()
    cql_steps: int = 5000
    seed: int = 0
    #: The policies trained, among the keys of ``METHODS``; the paper's contraction policy is required.
    methods: tuple[str, ...] = tuple(METHODS)

    def __post_init__(self):
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown or "contraction" not in self.methods:
            raise InputError("StudyConfig", "methods", f"expected names among {sorted(METHODS)}, including "
                                                       f"'contraction'; got {list(self.methods)}")

    @classmethod
    def smoke(cls, seed: int = 0) -> "StudyConfig":
        """A tiny study for tests: exercises every stage in about a minute, results meaningless."""
        return cls(episodes=6, dynamics_steps=100, policy_steps=20, family_size=2, n_starts=16, cql_steps=20,
                   mpc=MPCConfig(horizon=5, max_iter=1), seed=seed)

    @classmethod
    def quick(cls, seed: int = 0) -> "StudyConfig":
        """A first look in about three minutes: less data and training, 64 starts, no rate variant."""
        return cls(episodes=24, data_max_iter=40, dynamics_steps=400, policy_steps=200, family_size=2, n_starts=64,
                   cql_steps=150, methods=("contraction", "no_contraction"), seed=seed)


def _key(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _Stage:
    """A stage's folder and its marker ``stage.json`` (the key, and what :meth:`done` recorded).

    The marker is written last when the stage is done and removed first when it is redone, so a
    kill in between never leaves a marker vouching for files of another key.
    """

    def __init__(self, folder: Path, key: str, force: bool):
        self.folder, self.key, self.marker = folder, key, folder / "stage.json"
        doc = json.loads(self.marker.read_text()) if self.marker.exists() else {}
        self.cached = not force and doc.get("key") == key
        self.info = doc if self.cached else {}
        if not self.cached:
            self.marker.unlink(missing_ok=True)

    def done(self, **info: Any) -> None:
        write_json(self.marker, {"key": self.key, **info})


def run_study(systems: list, config: StudyConfig, out: Path, *, force: bool = False, progress=None,
              dataset: Dataset | None = None, spec: str | None = None, workers: int | None = 1) -> dict:
    """Run the study for each system (a spec or an :class:`AbstractSystem`) into ``out``.

    With ``dataset`` (one system only) the study starts from those trajectories instead of generating
    iLQR data. A system without true dynamics (:class:`~contractlearn.systems.DataSystem`) is then
    evaluated closed-loop on the learned model from held-out episodes' first states, and the report says
    what that cannot check.

    ``workers`` processes run independent stages side by side. A worker runs XLA on one thread, which
    rounds some reductions differently from two, so results agree with a one-process run only to
    rounding (which training can grow to about 1e-3 in an RMSE); each setting is deterministic. ``None`` picks two on a CPU with two or more cores and one on an accelerator
    (:func:`contractlearn._jobs.default_workers`; ``reproduce`` does this). Workers are spawned, so a
    script that asks for more than one must call this under ``if __name__ == "__main__":``. Systems
    given as objects, and a given dataset, run in this process.
    """
    from ._jobs import default_workers

    out = Path(out)
    if dataset is not None and len(systems) != 1:
        raise ValueError("a given dataset belongs to one system")
    t_start = time.perf_counter()
    task = progress.add_task("study", total=None, info="") if progress is not None else None

    def say(msg: str) -> None:
        if progress is not None:
            progress.update(task, description=msg)

    workers = default_workers() if workers is None else workers
    results: dict[str, Any] = {"systems": {}}
    if workers > 1 and dataset is None and all(isinstance(item, str) for item in systems):
        results["systems"] = _run_in_workers(systems, config, out, force, say, workers)
    else:
        for item in systems:
            system = make_system(item) if isinstance(item, str) else item
            results["systems"][system.name] = _run_system(
                system, config, out / system.name, force, say, dataset,
                spec if spec is not None else (item if isinstance(item, str) else None))
    results["timings_s"] = {"total": time.perf_counter() - t_start}
    doc = results if len(systems) > 1 else {**next(iter(results["systems"].values())), "timings_s": results["timings_s"]}
    write_json(out / "metrics.json", doc)
    from .report import write_report
    write_report(out, results, config)
    return results


def _dataset_digest(ds: Dataset) -> str:
    h = hashlib.sha256()
    for k in ("states", "controls", "next_states", "episode_ids"):
        h.update(np.ascontiguousarray(getattr(ds, k)).tobytes())
    return h.hexdigest()[:16]


def _run_system(system, config: StudyConfig, out: Path, force: bool, say, given: Dataset | None = None,
                spec: str | None = None) -> dict:
    """One system's whole study, every stage in this process."""
    spec = _write_system(out, spec, system)
    ds, data_key, t_data = _data_stage(system, config, out, force, say, given, spec)
    core = _core_stages(system, config, out, force, say, ds, data_key)
    cql = _cql_stage(system, ds, data_key, config, out / "cql", force, say) if "cql" in config.baselines else None
    return _finish(system, config, out, ds, {"data": t_data, **core}, cql, say, force)


def _write_system(folder: Path, spec: str | None, system) -> str | None:
    """Record in ``system.json`` how to rebuild the system (``certify`` and ``export`` read it); return the spec."""
    spec = portable_spec(spec)
    write_json(folder / "system.json", {"spec": spec, "card": system.describe()})
    return spec


def _run_in_workers(specs: list[str], config: StudyConfig, out: Path, force: bool, say, workers: int) -> dict:
    """The same stages as :func:`_run_system`, as a job graph: per system data, then CQL and the JAX
    stages side by side, then the evaluation of CQL, the figures and the summary in this process."""
    from ._jobs import Job, run_jobs

    systems = {}
    for item in specs:
        system = make_system(item)
        systems[system.name] = (_write_system(out / system.name, item, system), system)
    cfg = config.to_json()
    done: dict[str, Any] = {}  # run_jobs fills it as jobs finish; the summaries read it

    def summary(name: str) -> dict:
        spec, system = systems[name]
        ds, _ = _load_data(out / name, system)
        core = {"data": done[f"{name} data"], **done[f"{name} models"]}
        return _finish(system, config, out / name, ds, core, done.get(f"{name} CQL"), say, force)

    jobs = []
    for name, (spec, system) in systems.items():
        folder = str(out / name)
        n_models = config.family_size if name in config.family_systems else 1
        jobs.append(Job(f"{name} data", _data_job, (spec, cfg, folder, force), cost=1e9))
        # a rough cost in seconds, so that the longest jobs start first
        jobs.append(Job(f"{name} models", _core_job, (spec, cfg, folder, force), after=(f"{name} data",),
                        cost=config.policy_steps * (3 + 2 * (n_models - 1)) * 0.05))
        after = (f"{name} data", f"{name} models")
        if "cql" in config.baselines:
            jobs.append(Job(f"{name} CQL", _cql_job, (spec, cfg, folder, force), after=(f"{name} data",),
                            cost=config.cql_steps * 0.09))
            after += (f"{name} CQL",)
        jobs.append(Job(f"{name} summary", summary, (name,), after=after, local=True))

    def on_message(status: dict[str, str]) -> None:
        say(" | ".join(status.values()) or "study")

    results = run_jobs(jobs, workers, on_message=on_message, results=done)
    return {name: results[f"{name} summary"] for name in systems}


def _worker_context(spec: str, config_json: dict, folder: str):
    from ._jobs import report

    return make_system(spec), StudyConfig.from_json(config_json), Path(folder), report


def _data_job(spec, config_json, folder, force):
    system, config, folder, say = _worker_context(spec, config_json, folder)
    return _data_stage(system, config, folder, force, say, None, spec)[2]


def _core_job(spec, config_json, folder, force):
    system, config, folder, say = _worker_context(spec, config_json, folder)
    ds, data_key = _load_data(folder, system)
    return _core_stages(system, config, folder, force, say, ds, data_key)


def _cql_job(spec, config_json, folder, force):
    system, config, folder, say = _worker_context(spec, config_json, folder)
    ds, data_key = _load_data(folder, system)
    return _cql_stage(system, ds, data_key, config, folder / "cql", force, say)


def _load_data(folder: Path, system) -> tuple[Dataset, str]:
    """The data stage's dataset and key, as a finished data stage left them."""
    key = json.loads((folder / "data" / "stage.json").read_text())["key"]
    return Dataset.load(folder / "data" / "dataset.npz", system=system), key


def _data_stage(system, config: StudyConfig, out: Path, force: bool, say, given: Dataset | None,
                spec: str | None) -> tuple[Dataset, str, float]:
    name = system.name
    t = time.perf_counter()
    if given is not None:
        data_key = _key(name, "given", _dataset_digest(given), system.describe())
        stage = _Stage(out / "data", data_key, force)
        ds = dataclasses.replace(given, system_name=spec, info={**given.info, "system_card": system.describe()})
        if not stage.cached:
            ds.save(out / "data")
            stage.done()
    else:
        data_cfg = ILQRDataConfig(episodes=config.episodes, seed=config.seed, max_iter=config.data_max_iter)
        data_key = _key(name, data_cfg.to_json()) if spec in (None, name) else _key(spec, data_cfg.to_json())
        stage = _Stage(out / "data", data_key, force)
        if stage.cached:
            ds = Dataset.load(out / "data" / "dataset.npz", system=system)
        else:
            say(f"{name}: iLQR data ({config.episodes} episodes)")
            ds = generate_dataset(system, data_cfg, checkpoint_dir=out / "data")
            ds = dataclasses.replace(ds, system_name=spec or name)
            ds.save(out / "data")
            stage.done()
    return ds, data_key, time.perf_counter() - t


def _eval_setup(system, config: StudyConfig, ds: Dataset, model0) -> tuple[dict[str, Any], str]:
    """Where evaluation runs: the true dynamics from X0, or (dataset-only) the learned model."""
    if system.has_true_dynamics:
        return {"n_starts": config.n_starts, "seed": config.seed + 1000}, "true dynamics, starts drawn from X0"
    # the first states of episodes the model was not trained on
    _, val, test = ds.split(seed=DynamicsConfig().split_seed)
    firsts = np.stack([x[0] for d in (val, test) for x, _ in d.episodes()])
    return ({"x0s": jax.numpy.asarray(firsts, DTYPE), "step": model0},
            f"learned model 0, from the first states of the {len(firsts)} held-out episodes")


def _core_stages(system, config: StudyConfig, out: Path, force: bool, say, ds: Dataset, data_key: str) -> dict:
    """Dynamics (and family), the three policies and MPC, each evaluated: everything but CQL."""
    name = system.name
    timings: dict[str, float] = {}
    criterion = Criterion()

    # --- dynamics (and family) ---------------------------------------------------------------
    base = DynamicsConfig(steps=config.dynamics_steps, seed=config.seed)
    dyn_cfgs = family_configs(base, config.family_size) if name in config.family_systems else [base]
    models, dyn_reports, dyn_keys = [], [], []
    t = time.perf_counter()
    for i, cfg in enumerate(dyn_cfgs):
        key = _key(data_key, cfg.to_json())
        folder = out / f"dynamics_{i}"
        stage = _Stage(folder, key, force)
        if stage.cached:
            model = LearnedDynamics.load(folder / "model", n=system.n, m=system.m)
            report = json.loads((folder / "dynamics.json").read_text())
        else:
            say(f"{name}: dynamics model {i + 1}/{len(dyn_cfgs)}")
            model, rep = fit_dynamics(ds, angle_indices=system.angle_indices, config=cfg, checkpoint_dir=folder)
            model.save(folder / "model", system=name)
            report = rep.to_json()
            write_json(folder / "dynamics.json", report)
            stage.done()
        models.append(model)
        dyn_reports.append(report)
        dyn_keys.append(key)
    timings["dynamics"] = time.perf_counter() - t

    eval_kw, evaluated_on = _eval_setup(system, config, ds, models[0])

    def run_eval(ctrl):
        return evaluate(system, ctrl, criterion=criterion, **eval_kw)

    # --- policies and evaluation ---------------------------------------------------------------
    def policy_for(method: str, model_index: int):
        cfg = METHODS[method].replace(steps=config.policy_steps, seed=config.seed)
        key = _key(dyn_keys[model_index], cfg.to_json())
        folder = out / f"policy_{method}_{model_index}"
        stage = _Stage(folder, key, force)
        if stage.cached:
            pol, met, _ = load_policy(folder / "policy", system)
            return pol, met, stage.info["train_time_s"], key
        say(f"{name}: {method} policy on model {model_index + 1}")
        res = train_policy(system, models[model_index], ds.states, cfg, checkpoint_dir=folder)
        save_policy(folder / "policy", res.policy, res.metric, system, {"config": cfg.to_json()})
        stage.done(train_time_s=res.train_time_s)
        return res.policy, res.metric, res.train_time_s, key

    eval_id = _key(config.n_starts, config.seed, criterion.to_json(), evaluated_on, data_key)

    def evaluate_policy(method: str, model_index: int, with_rate: bool) -> tuple[dict, dict]:
        pol, met, train_time, key = policy_for(method, model_index)

        def run():
            say(f"{name}: evaluating {method} on model {model_index + 1}")
            ev, traj = run_eval(PolicyController(pol))
            summary = ev.summary()
            if with_rate and met is not None:
                summary.update(_rate_on_data(system, models[model_index], pol, met, ds.states, config.seed))
            return summary, _curves(ev, traj)

        summary, curve = _evaluation(out / f"policy_{method}_{model_index}" / "evaluation", _key(key, eval_id), force,
                                     run)
        return {**summary, "train_time_s": train_time}, curve

    methods_out: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    t = time.perf_counter()
    for method in config.methods:
        methods_out[method], curves[method] = evaluate_policy(method, 0, with_rate=True)
    timings["policies_and_evaluation"] = time.perf_counter() - t

    def evaluate_mpc(model_index: int) -> tuple[dict, dict]:
        def run():
            say(f"{name}: MPC on model {model_index + 1}")
            ctrl = MPCController.for_system(system, models[model_index], config.mpc)
            ev, traj = run_eval(ctrl)
            return {**ev.summary(), "config": config.mpc.to_json()}, _curves(ev, traj)  # wall time: timings_s

        return _evaluation(out / f"mpc_{model_index}", _key(dyn_keys[model_index], config.mpc.to_json(), eval_id),
                           force, run)

    if "mpc" in config.baselines:
        t = time.perf_counter()
        methods_out["mpc"], curves["mpc"] = evaluate_mpc(0)
        timings["mpc"] = time.perf_counter() - t

    family_rows = []
    if len(models) > 1:
        t = time.perf_counter()
        for i in range(len(models)):
            row = {"test_mse": dyn_reports[i]["test_mse"], "methods": {}}
            for method in [m for m in ("contraction", "no_contraction") if m in config.methods] + (
                    ["mpc"] if "mpc" in config.baselines else []):
                if i == 0:
                    row["methods"][method] = methods_out[method]
                    continue
                if method == "mpc":
                    row["methods"][method] = evaluate_mpc(i)[0]
                    continue
                summary, _ = evaluate_policy(method, i, with_rate=False)
                row["methods"][method] = {k: v for k, v in summary.items() if k != "train_time_s"}
            family_rows.append(row)
        timings["family"] = time.perf_counter() - t

    pendulum_traces = None
    if isinstance(system, DoublePendulum):
        pendulum_traces = _pendulum_traces(system, models[0], policy_for("contraction", 0)[0], config.seed)
    return {"timings_s": timings, "criterion": criterion.to_json(), "evaluated_on": evaluated_on, "eval_id": eval_id,
            "dynamics": dyn_reports[0], "methods": methods_out, "curves": curves, "model_family": family_rows,
            "pendulum_traces": pendulum_traces}


def _finish(system, config: StudyConfig, out: Path, ds: Dataset, core: dict, cql: dict | str | None, say,
            force: bool) -> dict:
    """Evaluate CQL (trained by :func:`_cql_stage`), draw the figures and assemble the system's summary."""
    timings = {"data": core["data"], **core["timings_s"]}
    methods_out, curves, notes = dict(core["methods"]), dict(core["curves"]), []
    if isinstance(cql, str):
        notes.append(cql)
    elif cql is not None:
        t = time.perf_counter()

        def run():
            from .cql import CQLController, load_cql

            model0 = None if system.has_true_dynamics else LearnedDynamics.load(out / "dynamics_0" / "model",
                                                                                n=system.n, m=system.m)
            eval_kw, _ = _eval_setup(system, config, ds, model0)
            say(f"{system.name}: evaluating CQL")
            algo = load_cql(out / "cql" / "cql", n=system.n, m=system.m)
            ev, traj = evaluate(system, CQLController(algo, system), criterion=Criterion.from_json(core["criterion"]),
                                **eval_kw)
            return ev.summary(), _curves(ev, traj)

        summary, curves["cql"] = _evaluation(out / "cql" / "evaluation", _key(cql["key"], core["eval_id"]), force, run)
        methods_out["cql"] = {**summary, "train_time_s": cql["train_time_s"], "config": cql["config"]}
        timings["cql"] = cql["stage_time_s"] + time.perf_counter() - t
    from .report import system_figures
    figures = system_figures(out.parent / "figures", system, curves, core["model_family"], core["pendulum_traces"],
                             Criterion.from_json(core["criterion"]))
    return {
        "system": system.name,
        "settings": system.describe(),
        "data": {"episodes": ds.num_episodes, "transitions": len(ds),
                 **{k: v for k, v in ds.info.items() if k not in ("generator_settings", "system_card")}},
        "dynamics": core["dynamics"],
        "criterion": core["criterion"],
        "evaluated_on": core["evaluated_on"],
        "has_true_dynamics": bool(system.has_true_dynamics),
        "methods": methods_out,
        "model_family": core["model_family"],
        "figures": figures,
        "notes": notes,
        "timings_s": timings,
    }


def _evaluation(folder: Path, key: str, force: bool, run) -> tuple[dict, dict]:
    """``run()``'s (summary, curves), cached as a stage of its own: ``folder/stage.json`` holds the
    summary and ``folder/curves.npz`` the curves."""
    stage = _Stage(folder, key, force)
    if stage.cached:
        with np.load(folder / "curves.npz", allow_pickle=False) as f:
            return stage.info["summary"], {"position_error": None, **{k: f[k] for k in f.files}}
    summary, curves = run()
    write_npz(folder / "curves.npz", **{k: v for k, v in curves.items() if v is not None})
    stage.done(summary=summary)
    return summary, curves


def _curves(ev, traj) -> dict[str, Any]:
    """What the figures need of one method's evaluation."""
    # plain arrays: they travel between processes
    return {"error": np.asarray(ev.error), "initial": np.asarray(ev.initial_error),
            "converged": np.asarray(ev.converged_error),
            "position_error": None if ev.position_error is None else np.asarray(ev.position_error),
            "states": np.asarray(traj.states)}


def _cql_stage(system, ds, data_key, config: StudyConfig, folder: Path, force: bool, say) -> dict | str:
    """Train CQL (or find it cached); a string explains why it was skipped."""
    from .errors import MissingExtra

    t = time.perf_counter()
    try:
        from .cql import CQLConfig, require_extra, save_cql, train_cql

        require_extra()
    except MissingExtra as exc:
        return f"CQL skipped: {exc}"
    cfg = CQLConfig(steps=config.cql_steps, seed=config.seed)
    key = _key(data_key, cfg.to_json())
    stage = _Stage(folder, key, force)
    if stage.cached:
        train_time = stage.info["train_time_s"]
    else:
        say(f"{system.name}: CQL ({cfg.steps} steps)")
        res = train_cql(ds, system, cfg, checkpoint_dir=folder)
        save_cql(folder / "cql", res.algo, system, cfg)
        stage.done(train_time_s=res.train_time_s)
        train_time = res.train_time_s
    return {"train_time_s": train_time, "config": cfg.to_json(), "stage_time_s": time.perf_counter() - t, "key": key}


def _rate_on_data(system, model, policy, metric, states, seed, n_points: int = 1024) -> dict[str, float]:
    """The exact rate rho on data points, and the paper's criterion C < 0 at one displacement each."""
    from .contraction import contraction_terms, sample_ball
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    xs = jnp.asarray(states[rng.choice(len(states), min(n_points, len(states)), replace=False)], DTYPE)
    scaling = StateScaling.from_box(system.state_box)
    g = closed_loop(model, policy)
    rho = np.asarray(jax.jit(lambda p: contraction_rates(metric, g, scaling, p))(xs))
    dz = sample_ball(jax.random.PRNGKey(seed), (xs.shape[0],), system.n, 0.1)
    after, before = jax.jit(jax.vmap(lambda x, d: contraction_terms(metric, g, scaling, x, d)))(xs, dz)
    return {"rho_lt_1_fraction": float(np.mean(rho < 1.0)), "rho_median": float(np.median(rho)),
            "rho_max": float(np.max(rho)), "C_neg_fraction": float(np.mean(np.asarray(after) < np.asarray(before)))}


def _pendulum_traces(system, model, policy, seed):
    """Two starts, the controlled learned model against the controlled true dynamics (paper Fig. 4)."""
    from .evaluation import rollout
    x0s = system.sample_initial(jax.random.PRNGKey(seed + 7), 2)
    ctrl = PolicyController(policy)
    true = rollout(system.step, ctrl, x0s, system.horizon).states
    learned = rollout(lambda x, u: model(x, u), ctrl, x0s.astype(DTYPE), system.horizon).states
    return {"true": np.asarray(true), "learned": np.asarray(learned)}
