"""``report.md`` for the study (paper Section 6.3): each system's tables, claims and figures (:mod:`.figures`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ._io import write_text
from .methods import CONTRACTION, CONTRACTION_RATE, NO_CONTRACTION, label
from .results import MethodResult, StudyResult, SystemResult

PAPER_TABLE = [
    ("5.67e-5", "1.905 ± 0.651", "2.391 ± 0.968", "2.161 ± 0.913"),
    ("8.19e-5", "2.026 ± 0.676", "2.528 ± 0.880", "2.966 ± 1.593"),
    ("1.14e-4", "2.214 ± 0.889", "3.315 ± 0.917", "6.458 ± 2.284"),
    ("1.58e-4", "2.891 ± 1.061", "5.392 ± 1.290", "N/A"),
    ("2.64e-4", "3.571 ± 1.252", "N/A", "N/A"),
]


def _num(v) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{v:.3g}"


def rollout_error_text(dyn: dict) -> str:
    """The open-loop error at the longest horizon the held-out episodes allow."""
    finite = {int(k): v for k, v in dyn.get("rollout_error", {}).items() if v is not None and np.isfinite(v)}
    if not finite:
        return "no multi-step rollout error (episodes too short)"
    h = max(finite)
    return f"{h}-step rollout error {finite[h]:.3g}"


def _pct(v) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{v:.1%}"


def _cell(s: MethodResult) -> str:
    return f"{s.rmse_mean:.3f} ± {s.rmse_std:.3f}" if s.stabilizing else "N/A"


def write_report(out: Path, results: StudyResult, config, system_notes: dict[str, str] | None = None) -> None:
    """``report.md``: each system's tables, claims and figures. ``system_notes`` adds, per system, what
    the system says of itself (:attr:`AbstractSystem.report_note`)."""
    system_notes = system_notes or {}
    lines = ["# contractlearn study", "", *_budget_note(config), f"Settings: `{config.to_json()}`", "",
             "Each system's section says where its controllers were evaluated (the true dynamics from seeded "
             "starts in X0, unless the system is known only from data). A start is stabilised when its converged "
             "error (mean of the last 10 steps) is below 10% of its initial error; a method is N/A when fewer "
             "than 90% of its starts are.", ""]
    for name, r in results.systems.items():
        lines += _system_section(name, r, system_notes.get(name, ""))
        lines += verified_section(Path(out) / name)
    wall = results.timings_s
    lines.append(f"Total wall time: {wall['total']:.0f} s" + (
        f" (this replicate's jobs, from its first to its last; the replicates' graph took {wall['graph']:.0f} s)."
        if "graph" in wall else "."))
    write_text(Path(out) / "report.md", "\n".join(lines) + "\n")


def verified_section(folder: Path) -> list[str]:
    """What ``contractlearn verify`` found for this system (its ``verification.json``), or how to run it."""
    path = Path(folder) / "verification.json"
    lines = ["### Verified (docs/certificate.md)", ""]
    if not path.exists():
        return lines + [f"Not run. `contractlearn verify --run {folder}` bounds rho soundly over boxes of X0; the "
                        "rates above are sampled.", ""]
    doc = json.loads(path.read_text())
    lines += ["| policy / closed loop | verified (of X0) | falsified | undecided | largest verified box at x_r | "
              "guaranteed starts: share of X0 / box at x_r | forward-invariant verified set: share / holds X0 | "
              "visited states in verified boxes | guarantee |",
              "|---|---|---|---|---|---|---|---|---|"]
    for key, v in doc.items():
        visited = "-" if v.get("visited_in_verified") is None else f"{v['visited_in_verified']:.1%}"
        basin = v.get("guaranteed_starts")
        holds_x0 = basin is not None and basin.get("contains_x0", basin["contains_region"])  # older files: region X0
        starts = "none" if basin is None else ("all of X0" if holds_x0 else "all of the region" if basin["contains_region"]
                                                else f"{basin.get('volume_fraction', float('nan')):.3g} / "
                                                     f"{basin['box_fraction']:.3g}")
        if not holds_x0 and (v.get("lyapunov") or {}).get("holds"):
            starts = "all of X0 (a Lyapunov function carries them to the ball)"
        inv = v.get("invariant_set")
        invariant = "none" if inv is None else f"{inv['volume_fraction']:.1%} / {'yes' if inv['contains_x0'] else 'no'}"
        lines.append(f"| {key} | {v.get('x0_verified_fraction', v['verified_fraction']):.2%} | "
                     f"{v['falsified_fraction']:.2%} | {v['undecided_fraction']:.2%} | {v['largest_centred_box']:.3g} | "
                     f"{starts} | {invariant} | {visited} | {v['guarantee'] or 'none'} |")
    carried = [f"- **{key}, to the robot** ({v['transfer']['data_points']} data transitions in the verified ball): "
               f"{v['transfer']['verdict']}." for key, v in doc.items() if v.get("transfer")]
    lines += [""] + carried if carried else []
    return lines + ["", "Falsified and undecided shares, and the boxes at x_r, are of the region verified (X0 unless "
                    "given); boxes at x_r are fractions of its half-widths. The guaranteed starts are a ball inside a "
                    "verified set (a box, or a metric ball about x_r that may reach beyond X0) from which every trajectory "
                    "provably converges, or all of X0 where its trajectories are proven to reach that ball; the forward-invariant set is a union of verified boxes that g maps into itself "
                    "(docs/certificate.md).", ""]


def _equilibrium_text(eq: dict) -> list[str]:
    """What the learned methods took for u_r (estimated from model 0), beside the true u_r."""
    if not eq:
        return []
    vec = lambda v: "[" + ", ".join(f"{x:.4g}" for x in v) + "]"  # noqa: E731
    text = (f"Equilibrium input seen by the policies and MPC: u_r' = {vec(eq['u_ref'])}, estimated from the learned "
            f"model (residual ||f'(x_r, u_r') - x_r|| = {eq['residual']:.3g})")
    if eq.get("u_ref_true") is not None:
        text += f"; the true u_r is {vec(eq['u_ref_true'])} (distance {eq['distance_to_true']:.3g}), used by none of them"
    return [text + ".", ""]


def _tracking_text(tracking: str | None) -> list[str]:
    if tracking is None:  # a result written before the form was recorded
        return []
    form = ("its final error after k steps (the paper's)" if tracking == "final"
            else "its mean error over the k steps (`--tracking mean`), not the paper's final error")
    return [f"The contraction policies' L_tr measured each tracking rollout by {form}.", ""]


def _data_text(data: dict) -> str:
    """The data line: how many episodes were asked for, kept and dropped (leaving X), and how many reached x_r."""
    if "reached_fraction" not in data:
        return f"Data: {data.get('episodes')} given episodes. "
    kept, asked = data.get("episodes"), data.get("episodes_asked", data.get("episodes"))
    dropped = data.get("episodes_rejected_outside_box", 0)
    short = f" **Only {kept} of {asked} asked for were kept.**" if kept != asked else ""
    return (f"Data: {kept} of {asked} iLQR episodes asked for kept ({dropped} solves dropped for leaving X); "
            f"{data['reached_fraction']:.1%} of those kept end within {data.get('reach_tolerance', 0.1)} of x_r.{short} ")


def _tuning_text(settings: dict) -> list[str]:
    """The metric's bound and the rate variant's margin, where the study set them."""
    given = [f"{k} {settings[k]:g}" for k in ("metric_gamma", "rate_margin") if settings.get(k)]
    return [f"Metric and rate settings: {'; '.join(given)} (`--metric-gamma`, `--rate-margin`).", ""] if given else []


def _system_section(name: str, r: SystemResult, note: str) -> list[str]:
    st = r.settings
    lines = [f"## {name}", "", f"Boxes and reference: `{st['state_box']}` (X), "
             f"`{st['control_box']}` (U), `{st['initial_box']}` (X0), x_r = `{st['x_ref']}`.", "",
             _data_text(r.data) +
             f"Dynamics: one-step test MSE {r.dynamics['test_mse']:.3g}, {rollout_error_text(r.dynamics)} "
             "(open-loop, held-out test episodes).", "",
             *_tracking_text(st.get("tracking")),
             *([f"Every policy was also pulled toward MPC's closed loops on the learned model (the teacher, weight "
                f"{st['teacher_weight']:g}; `--teacher-weight`), alike.", ""] if st.get("teacher_weight") else []),
             *_tuning_text(st),
             *_equilibrium_text(r.equilibrium),
             f"Evaluated on: {r.evaluated_on}.", "",
             "| method | RMSE | stabilised | diverged | median converged error | median converged position error | rho<1 on data | E[C]<0 on data |",
             "|---|---|---|---|---|---|---|---|"]
    for m, s in r.methods.items():
        lines.append(f"| {label(m)} | {_cell(s)} | {s.stabilized_fraction:.1%} | {s.diverged_fraction:.1%} | "
                     f"{s.converged_error_median:.3g} | "
                     f"{_num(s.converged_position_error_median)} | "
                     f"{_pct(s.rho_lt_1_fraction)} | {_pct(s.EC_neg_fraction)} |")
    lines.append("")
    lines += fallback_text(r)
    if note:
        lines += [note, ""]
    if r.model_family:
        fam_methods = list(r.model_family[0].methods)
        lines += ["### Model mismatch (paper Table 1)", "",
                  "| model | test MSE | " + " | ".join(label(k) for k in fam_methods) + " |",
                  "|---|---|" + "---|" * len(fam_methods)]
        for i, row in enumerate(r.model_family):
            cells = " | ".join(_cell(row.methods[k]) for k in fam_methods)
            lines.append(f"| {i + 1} | {row.test_mse:.3g} | {cells} |")
        lines += ["", "The paper's numbers (its boxes and starts are unknown; compare orderings, not values):", "",
                  "| test loss | contraction | no contraction | MPC |", "|---|---|---|---|"]
        lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in PAPER_TABLE]
        lines.append("")
    if not r.has_true_dynamics:
        lines += ["### What this study cannot check", "",
                  "This system is known only from its data, so:", "",
                  "- every closed-loop figure above is on the learned model, not on the robot: a policy that "
                  "stabilises the model may not stabilise the robot, by as much as the model is wrong off the data;",
                  "- the model's error is measured only on held-out episodes (open-loop prediction), not on the "
                  "states a new controller visits;",
                  "- the certificate's L_{f-f'} and e_max come from held-out transitions; they are estimates, "
                  "not bounds, and Proposition 2 is no guarantee for the robot (see docs/certificate.md);",
                  "- the boxes X, U and X0 are the data's ranges unless a system card gave them.", ""]
    for text in [s.note for s in r.skipped] + list(r.notes):
        lines += [f"Note: {text}", ""]
    if r.robustness is not None:
        lines += _robustness_section(r)
    lines += ["### The paper's claims, as measured here (one training seed: this run only)", "",
              "a is the contraction policy (paper loss), b the paper's ablation (the same loss without the "
              "penalty); each row gives a vs b and a paired test over the same starts, its effect positive where "
              "it favours a. One seed tests these two trained policies, not the method: `contractlearn reproduce "
              "--seeds K` pairs K seeds and gives verdicts.", "", "| claim | measured |", "|---|---|"]
    lines += [f"| {c} | {v} |" for c, v in claims(r)]
    lines.append("")
    for fig in r.figures:
        lines += [f"![{fig}](figures/{fig})", ""]
    return lines


def _robustness_section(r: SystemResult) -> list[str]:
    rb = r.robustness
    assert rb is not None
    methods = list(r.methods)
    lines = ["### Robustness (docs/robustness.md)", "",
             "Each cell: stabilised fraction · RMSE (every start, diverged ones capped) · median converged error.",
             "", "| scenario | " + " | ".join(label(m) for m in methods) + " |", "|---|" + "---|" * len(methods)]
    cell = lambda s: "—" if s is None else (f"{s.stabilized_fraction:.0%} · {s.rmse_mean:.3g} · "  # noqa: E731
                                           f"{s.converged_error_median:.3g}")
    lines.append("| nominal | " + " | ".join(cell(r.methods.get(m)) for m in methods) + " |")
    for name, row in rb.results.items():
        lines.append(f"| {name} | " + " | ".join(cell(row.get(m)) for m in methods) + " |")
    lines += [""] + [f"- {name}: {text}" for name, text in rb.scenarios.items()] + [""]
    if rb.tubes:
        lines += ["Under process noise, the tube that contraction predicts (scaled units, docs/robustness.md): "
                  "beta and the metric's singular values are sampled on the visited states of the true closed "
                  "loop, so the bound is an estimate, not a guarantee.", "",
                  "| policy | beta | delta | kappa | predicted ultimate bound | measured converged (median / max) | "
                  "starts within |", "|---|---|---|---|---|---|---|"]
        for m, t in rb.tubes.items():
            bound = t.get("ultimate_bound")
            lines.append(f"| {label(m)} | {t['beta']:.4g} | {t['delta']:.3g} | {t['sigma_hi'] / t['sigma_lo']:.3g} | "
                         f"{'none (beta >= 1)' if bound is None else f'{bound:.3g}'} | "
                         f"{t['converged_median']:.3g} / {t['converged_max']:.3g} | {_pct(t['within_bound_fraction'])} |")
        lines.append("")
    return lines


#: Below this stabilised fraction a policy is reported as failing where MPC does better.
FALLBACK_BELOW = 0.9


def fallback_text(r: SystemResult) -> list[str]:
    """Say so when a trained policy stabilises under :data:`FALLBACK_BELOW` of the starts while MPC on the
    same learned model stabilises more, and say what works."""
    from .methods import REGISTRY, PolicyMethod

    mpc = r.methods.get("mpc")
    failing = [m for m, s in r.methods.items() if isinstance(REGISTRY.get(m), PolicyMethod)
               and s.stabilized_fraction < FALLBACK_BELOW and mpc is not None
               and mpc.stabilized_fraction > s.stabilized_fraction]
    if not failing:
        return []
    which = ", ".join(f"{label(m)} {r.methods[m].stabilized_fraction:.0%}" for m in failing)
    teacher = ("" if (r.settings or {}).get("teacher_weight") else
               " To train the policies toward it, rerun with MPC as their teacher (`reproduce --teacher-weight 10`): "
               "on a torque-limited pendulum that must swing up, that took every policy from 64% to 100% "
               "(docs/results.md).")
    return [f"**Policies that fail here.** Stabilised on {r.evaluated_on}, under {FALLBACK_BELOW:.0%}: {which}; "
            f"MPC on the same learned model stabilised {mpc.stabilized_fraction:.0%} of the same starts. The model "
            f"knows a way to x_r that these policies did not learn.{teacher} MPC itself: "
            "`contractlearn.MPCController.for_system(system, model)` runs it on the learned model from Python "
            "(docs/baselines.md). `export` writes policies only; MPC needs an iLQR solve each step beside the "
            "model.", ""]


def _budget_note(config) -> list[str]:
    """Say so, first, when a study ran on smaller budgets than the full study's (``--quick``, ``--smoke``)."""
    from .policy_training import PolicyConfig
    from .dynamics import DynamicsConfig

    # None stands for the training config's own default: show the number
    default = {"dynamics_batch": DynamicsConfig().batch_size, "policy_batch": PolicyConfig().batch_size,
               "policy_starts": PolicyConfig().n_starts}
    full, mine = ({k: default.get(k) if v is None else v for k, v in c.to_json().items()}
                  for c in (type(config)(seed=config.seed), config))
    cut = [f"{k} {mine[k]} (full study: {full[k]})" for k in
           ("episodes", "data_max_iter", "dynamics_steps", "dynamics_batch", "policy_steps", "policy_batch",
            "policy_starts", "family_size", "family_shared_network", "n_starts", "cql_steps", "bc_steps", "methods", "scenarios",
            "baselines") if mine[k] != full[k]]
    if not cut:
        return []
    return [f"**A reduced study.** It ran with smaller budgets than the full study: {'; '.join(cut)}. Its numbers "
            "are a first look, not the study's results; run `contractlearn reproduce` without `--quick` for those.", ""]


def claims(r: SystemResult) -> list[tuple[str, str]]:
    """The paper's claims as this run measured them: for each, the two policies' values and the paired
    test over the same starts (:mod:`contractlearn.paired`). One training seed tests these two trained
    policies, not the method, so no claim gets a verdict here; ``reproduce --seeds K`` gives those."""
    m = r.methods
    if NO_CONTRACTION.name not in m:
        return [("every claim", "not measured: the paper's ablation (no_contraction) was not run")]
    c, nc = m[CONTRACTION.name], m[NO_CONTRACTION.name]
    tests = {t.claim: t for t in r.start_tests}
    values = {
        "lower tracking RMSE than no contraction": f"RMSE {c.rmse_mean:.3f} vs {nc.rmse_mean:.3f}",
        "lower converged error": f"median {c.converged_error_median:.3g} vs {nc.converged_error_median:.3g}",
        "lower variance over starts (RMSE std)": f"RMSE std {c.rmse_std:.3f} vs {nc.rmse_std:.3f}",
        "stabilises more starts": f"{c.stabilized_fraction:.0%} vs {nc.stabilized_fraction:.0%}",
    }
    out = [(claim, f"{value}; " + (tests[claim].text() if claim in tests else "no per-start test recorded"))
           for claim, value in values.items()]
    fam = r.model_family
    if fam:
        cr = [row.methods[CONTRACTION.name].rmse_mean for row in fam]
        ncr = [row.methods[NO_CONTRACTION.name].rmse_mean for row in fam]
        ok_c = [row.methods[CONTRACTION.name].stabilizing for row in fam]
        ok_nc = [row.methods[NO_CONTRACTION.name].stabilizing for row in fam]
        # how far down the family each still stabilises; the RMSE growth alone says nothing once both fail
        last_c = max((i + 1 for i, good in enumerate(ok_c) if good), default=0)
        last_nc = max((i + 1 for i, good in enumerate(ok_nc) if good), default=0)
        out.append(("degrades gracefully with model error",
                    f"still stabilising up to model {last_c} of {len(fam)} against {last_nc}; RMSE grows "
                    f"x{cr[-1] / cr[0]:.2f} vs x{ncr[-1] / ncr[0]:.2f} from best to worst model"))
        only_c = [i + 1 for i, (a, b) in enumerate(zip(ok_c, ok_nc)) if a and not b]
        only_nc = [i + 1 for i, (a, b) in enumerate(zip(ok_c, ok_nc)) if b and not a]
        out.append(("N/A pattern: contraction stabilises where the ablation does not",
                    f"contraction N/A on {len(fam) - sum(ok_c)} of {len(fam)} models, the ablation on "
                    f"{len(fam) - sum(ok_nc)}; only contraction stabilises on models {only_c or 'none'}, only the "
                    f"ablation on {only_nc or 'none'}"))
    rate_result = m.get(CONTRACTION_RATE.name)
    rate = (f"rate variant: {rate_result.rho_lt_1_fraction:.0%}" if rate_result is not None
            and rate_result.rho_lt_1_fraction is not None else "the rate variant was not run")
    nan = float("nan")
    out.append(("the paper's averaged criterion certifies contraction",
                f"E[C]<0 on {c.EC_neg_fraction if c.EC_neg_fraction is not None else nan:.0%} of data points but rho<1 on only "
                f"{c.rho_lt_1_fraction if c.rho_lt_1_fraction is not None else nan:.0%} ({rate})"))
    return out
