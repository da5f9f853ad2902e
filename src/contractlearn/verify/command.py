"""The ``contractlearn verify`` command (registered by :mod:`contractlearn.cli`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..console import choices, console, progress_bar
from ..methods import CONTRACTION_RATE


def _region(spec: str, system):
    """X0 (``x0``), or a box from a JSON file ``{"low": [...], "high": [...]}`` in the system's units."""
    from ..errors import InputError
    from ..systems import Box

    if spec == "x0":
        return system.initial_box
    path = Path(spec)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(path, None, f"expected x0 or a JSON file {{\"low\": [...], \"high\": [...]}} ({exc})") from None
    for key in ("low", "high"):
        value = doc.get(key) if isinstance(doc, dict) else None
        if not isinstance(value, list) or len(value) != system.n or not all(isinstance(v, (int, float)) for v in value):
            raise InputError(path, key, f"expected a list of {system.n} numbers (the system's state size)")
    if any(a >= b for a, b in zip(doc["low"], doc["high"])):
        raise InputError(path, "high", "expected every entry above its low")
    box_lo, box_hi = system.state_box.low, system.state_box.high
    if any(a < float(lo) or b > float(hi) for a, b, lo, hi in zip(doc["low"], doc["high"], box_lo, box_hi)):
        raise InputError(path, "low", "expected a box inside the state box X")
    return Box(doc["low"], doc["high"])


Dynamics = choices("Dynamics", "learned", "true")
Form = choices("Form", "taylor-model", "mean-value")


def verify(
    run: Path = typer.Option(..., help="a system folder of `reproduce` (holding dynamics_0/, policy_*_0/)"),
    policy: Optional[str] = typer.Option(None, "--method", "--policy", help="a contraction policy of the folder "
                                         f"(default: {CONTRACTION_RATE.name} where the folder has it, else the "
                                         "first policy with a metric)"),
    dynamics: Dynamics = typer.Option("learned", help="learned (the model's closed loop f'(x, u(x))) or true "
                                                  "(the system's own step, where the run has one)"),
    region: str = typer.Option("x0", help="x0, or BOX.json: {\"low\": [...], \"high\": [...]} in the system's units"),
    boxes: Optional[int] = typer.Option(None, min=1, help="boxes bounded by the search over the region: the work "
                                        "budget, which decides the verdicts (the same on any machine); default "
                                        "1000000 on the learned loop, 200000 on the true"),
    budget_s: float = typer.Option(900.0, min=1.0, help="wall-clock cap for all the searches (compilation not "
                                   "counted); the output names any search it cut short"),
    beta: float = typer.Option(0.999, min=0.0, max=1.0, help="verified means rho <= beta on the whole box; "
                               "a rate in (0, 1)"),
    batch: Optional[int] = typer.Option(None, min=1, help="boxes bounded per compiled call (default 64; 4 for the "
                                        "second-order form above 6 states: larger batches hung XLA on a 2-core CPU)"),
    form: Form = typer.Option("taylor-model", help="the bound on rho: taylor-model (second-order Taylor models "
                             "through the closed loop) or mean-value (interval Jacobians; docs/certificate.md)"),
    taylor: Optional[bool] = typer.Option(None, "--taylor/--no-taylor", help="with --form mean-value: also bound rho "
                                          "by the second-order form; default: on the learned loop only"),
    x0_ball: bool = typer.Option(True, "--x0-ball/--no-x0-ball", help="search the metric ball about x_r that, "
                                 "verified whole, guarantees every start in X0"),
    lyapunov: bool = typer.Option(True, "--lyapunov/--no-lyapunov", help="fit a quadratic Lyapunov function on "
                                  "sampled transitions and prove it falls on a set that holds X0, down to the "
                                  "guaranteed ball"),
    lyapunov_cells: int = typer.Option(30_000, min=1, help="cells of the Lyapunov step's search: its work budget "
                                       "(a counterexample to V's decrease may show only at a finer split)"),
):
    """Verify contraction soundly: bound rho over boxes of a region, split until verified or falsified."""
    from ..errors import InputError
    from ..study import RunFolder
    from .run import verify_run
    from .verify import DEFAULT_BOXES, VerifyConfig

    dynamics, form = dynamics.value, form.value
    if not 0.0 < beta < 1.0:  # the guaranteed ball's radius divides by 1 - beta
        raise typer.BadParameter(f"expected a rate in (0, 1), got {beta}", param_hint="--beta")
    folder = RunFolder(run)
    policy = policy or folder.default_policy("verify", with_metric=True)
    folder.require_policy(policy, "verify", with_metric=True)
    system = folder.load_system()
    if system is None:
        raise InputError(folder.system_file, None, "verify needs the run's system.json (a folder of `reproduce`)")
    box = _region(region, system)
    boxes = boxes or DEFAULT_BOXES[dynamics]
    cfg = VerifyConfig(beta=beta, boxes=boxes, budget_s=budget_s, batch=batch, taylor=taylor,
                       taylor_model=form == "taylor-model", x0_ball=x0_ball, lyapunov=lyapunov,
                       lyapunov_cells=lyapunov_cells)
    with progress_bar() as bar:
        task = bar.add_task(f"verify {policy} ({dynamics})", total=boxes, info="compiling")

        def show(d):
            if d.get("stage") == "lyapunov":  # the main search's bar is full by then: say what runs
                bar.update(task, info=f"Lyapunov function: {d['boxes']} cells, {d['elapsed_s']:.0f} s")
            else:
                bar.update(task, completed=min(d["bounded"], boxes),
                           info=f"{d['boxes']} boxes, {d['verified']:.1%} verified, {d['elapsed_s']:.0f} s")
        done = verify_run(folder, policy, dynamics, region=box, config=cfg, progress=show, system=system)
    result = done.result
    console.print(f"{policy} on the {dynamics} closed loop over {'X0' if region == 'x0' else region}: "
                  f"verified {result.verified_fraction:.2%} of the volume, falsified {result.falsified_fraction:.2%}, "
                  f"undecided {result.undecided_fraction:.2%} ({sum(result.boxes.values())} boxes)")
    if region != "x0":
        console.print(f"X0: {result.x0_verified_fraction:.2%} of its volume verified")
    console.print(f"largest verified box centred at x_r: {result.largest_centred_box:.3g} of the region's half-widths")
    inv = result.invariant_set
    console.print("forward-invariant union of verified boxes about x_r: " + (
        "none" if inv is None else f"{inv['volume_fraction']:.2%} of the region ({inv['boxes']} boxes, rate "
                                   f"{inv['rate']:.4f}), {'holding' if inv['contains_x0'] else 'not holding'} X0"))
    xb = result.x0_ball
    if xb is not None:
        console.print(f"metric ball about x_r that would carry X0's guarantee (radius {xb['radius']:.3g}): "
                      + ("verified whole" if xb["verified"] else
                         "not verified whole" + (f" ({xb['boxes']['verified']} verified, {xb['boxes']['falsified']} "
                                                 f"falsified, {xb['boxes']['undecided']} undecided boxes)"
                                                 if xb["boxes"] else " (no finite metric bounds)"))
                      + f", {xb['time_s']:.0f} s")
    lyap = result.lyapunov
    if lyap is not None:
        cells = lyap["cells"]
        console.print("quadratic Lyapunov function on a set that holds X0: " + (
            "none fitted on the sampled transitions" if lyap["fitted_rate"] is None else
            ("proven to fall" if lyap["holds"] else "not proven") + f" (fitted rate {lyap['fitted_rate']:.3f}; "
            f"{cells['verified']} cells verified, {cells['undecided']} undecided, {cells['falsified']} falsified)")
            + f", {lyap['time_s']['total_s']:.0f} s")
    if result.visited_in_verified is not None:
        console.print(f"true closed-loop states (starts in X0, every step) in verified boxes: "
                      f"{result.visited_in_verified:.1%}")
    tr = result.transfer
    if tr is not None:
        console.print(f"to the true system ({tr['data_points']} data transitions in the verified ball of E-radius "
                      f"{tr['set_radius']:.3g}): {tr['verdict']}")
    if result.cut_short:
        console.print(f"[bold]the wall-clock cap ({budget_s:g} s) cut short {', '.join(result.cut_short)}[/bold]: "
                      "those verdicts depend on this machine's speed; raise --budget-s for the work budget's")
    console.print(f"guarantee: {result.guarantee}" if result.guarantee else
                  "no guarantee: no verified box about x_r holds a ball of starts that provably converge "
                  "(docs/certificate.md)")
    console.print(f"wrote {done.json}, {done.figure} and {done.boxes} (the boxes, scaled coordinates)")
