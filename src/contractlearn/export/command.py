"""The ``contractlearn export`` command (registered by :mod:`contractlearn.cli`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..console import SYSTEM_HELP, choices, console, system_option
from ..methods import CONTRACTION_RATE, POLICIES


Format = choices("Format", "numpy", "onnx")
Precision = choices("Precision", "float64", "float32")


def export(
    run: Path = typer.Option(..., help="a system folder of `reproduce`, or a `train` output folder"),
    policy: Optional[str] = typer.Option(None, "--method", "--policy", help="with a reproduce folder: a policy "
                                         f"method ({', '.join(POLICIES)}); default: {CONTRACTION_RATE.name} where "
                                         "the folder has it, else the first policy it holds"),
    format: Format = typer.Option("numpy", help="numpy (dependency-free weights plus a NumPy forward function) or "
                                             "onnx (a policy.onnx graph; the onnx extra)"),
    out: Optional[Path] = typer.Option(None, help="output folder (default RUN/export/POLICY)"),
    system: Optional[str] = typer.Option(None, help=SYSTEM_HELP + " (default: the run's)"),
    with_metric: bool = typer.Option(True, "--metric/--no-metric", help="export Theta(x) beside u(x) where the "
                                                                        "policy has a metric"),
    precision: Precision = typer.Option("float64", help="onnx: float64 (as contractlearn's controllers run the policy, "
                                                  "which the study evaluated) or float32 (as the networks train)"),
):
    """Export a trained policy (and its metric) for deployment without JAX or contractlearn."""
    import numpy as np
    import jax

    from . import export_numpy, verify_numpy
    from ..policy import load_policy
    from ..checkpoint import read_header
    from ..study import RunFolder

    format, precision = format.value, precision.value
    folder = RunFolder(run)
    path, label = folder.policy_file(policy)
    sys_ = system_option(system) if system else folder.load_system()
    if sys_ is None:
        name = read_header(path, kind="policy").get("system")
        if not name:
            raise typer.BadParameter("the policy names no system; pass one", param_hint="--system")
        sys_ = system_option(name)
    pol, met, header = load_policy(path, sys_)
    met = met if with_metric else None
    obs = getattr(sys_, "observation", None)  # a policy trained in angles of (cos, sin) observations reads them
    if obs is not None:
        console.print(f"the exported policy reads the {obs.n_obs} observations: each (cos, sin) pair {list(obs.pairs)} "
                      "becomes its angle inside it")
    target = out or folder.export(label)
    if format == "onnx":
        from .onnx_graph import export_onnx, verify_onnx

        file = export_onnx(pol, target / "policy.onnx", met, dtype=np.dtype(precision), observation=obs)
        check = verify_onnx(file, pol, met, np.asarray(sys_.state_box.sample(jax.random.PRNGKey(0), 2048)), obs)
        theta = f", Theta by {check['theta_max_abs_diff']:.2g}" if "theta_max_abs_diff" in check else ""
        console.print(f"wrote {file}; run by onnxruntime on 2048 states of X it differs from the {precision} JAX "
                      f"policy by {check['u_max_abs_diff']:.2g} in u{theta}")
        return
    export_numpy(pol, target, met, info={"system": sys_.describe(), "source": str(path)}, observation=obs)
    check = verify_numpy(target, pol, met, np.asarray(sys_.state_box.sample(jax.random.PRNGKey(0), 1024)), obs)
    console.print(f"wrote {target / 'policy.npz'} and {target / 'policy_numpy.py'}; on 1024 states of X the NumPy "
                  f"policy differs from the policy as contractlearn's controllers run it (float64) by "
                  f"{check['u_vs_float64_jax']:.2g}, and from its float32 training-time evaluation by "
                  f"{check['u_vs_float32_jax']:.2g} (float32 rounding)")
