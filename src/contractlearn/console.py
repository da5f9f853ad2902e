"""What the command line shows: progress bars and tables (rich)."""

from __future__ import annotations

import sys

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

#: Messages, warnings and progress go to stderr; results (tables) to stdout.
console = Console(stderr=True)


def progress_bar() -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                    transient=False)


def results_table(result) -> Table:
    """The study's RMSE table (a :class:`~contractlearn.results.StudyResult`)."""
    where = "; ".join(sorted({r.evaluated_on for r in result.systems.values()}))
    table = Table(title=f"tracking-error RMSE ({where})")
    for col in ("system", "method", "RMSE", "stabilised", "median converged"):
        table.add_column(col)
    for name, sysres in result.systems.items():
        for meth, s in sysres.methods.items():
            rmse = f"{s.rmse_mean:.3f} ± {s.rmse_std:.3f}" if s.stabilizing else "N/A"
            table.add_row(name, meth, rmse, f"{s.stabilized_fraction:.0%}", f"{s.converged_error_median:.3g}")
    return table


def print_certificate(name, cert, choices) -> None:
    t = Table(title=f"certificate: {name} (box-scaled units)")
    t.add_column("quantity")
    for c in choices:
        t.add_column(c)
    lip = cert.lipschitz
    for key, label in (("f_minus_fprime", "L_{f-f'}"), ("fprime", "L_f'"), ("u", "L_u"), ("g", "L_f'(x,u(x))"), ("C", "L_C")):
        t.add_row(label, *[("n/a" if lip[key][f] is None else f"{lip[key][f]:.4g}")
                           for f in ("sampled_max", "evt_upper", "naive_bound")])
    t.add_row("tau", *[f"{cert.tau[c]:.4g}" for c in choices])
    t.add_row("epsilon", *["n/a" if cert.epsilon[c] is None else f"{cert.epsilon[c]:.4g}" for c in choices])
    t.add_row("zeta", *["n/a" if cert.zeta[c] is None else f"{cert.zeta[c]:.4g}" for c in choices])
    for c_key in ("lambda_eps_tau_Lg", "lambda_(eps_tau+Theta_F)_Lffp_(1+Lu)", "lhs", "margin",
                  "largest_passing_L_f_minus_fprime"):
        t.add_row(c_key, *[("n/a" if cert.proposition2[c].get(c_key) is None else f"{cert.proposition2[c][c_key]:.4g}")
                           for c in choices])
    t.add_row("Proposition 2", *[{True: "holds", False: "does not hold", None: "n/a"}[cert.proposition2[c].get("holds")]
                                 for c in choices])
    Console().print(t)
    d, u = cert.contraction["data"], cert.contraction["uniform_X"]
    Console().print(f"e_max train {cert.data_fit['e_max_train']:.3g}, held-out {cert.data_fit['e_max_held_out']:.3g}; "
                    f"D >= {cert.coverage['D']:.3g} (sampled lower bound); gamma {cert.gamma:.3g}")
    Console().print(f"data: E[C]<0 on {d['C_neg_fraction']:.1%} (max {d['C_max']:.3g}, p95 {d['C_p95']:.3g}); "
                    f"rho<1 on {d['rho_lt_1_fraction']:.1%} (max {d['rho_max']:.3g}, p95 {d['rho_p95']:.3g})")
    Console().print(f"uniform X: E[C]<0 on {u['C_neg_fraction']:.1%}; rho<1 on {u['rho_lt_1_fraction']:.1%} "
                    f"(max {u['rho_max']:.3g}); min sigma(Theta) {min(d['sigma_min_theta'], u['sigma_min_theta']):.3g}")
    for k, v in cert.verdict.items():
        Console().print(f"{k}: {v}")


def _command_line_error(exc: Exception):
    """The command-line library's own error class (a bad option, a missing value), or ``None``.

    typer raises click's exceptions, or those of the copy of click it carries: both derive from the
    ancestor of ``typer.BadParameter`` named ClickException."""
    import typer

    base = next((c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException"), None)
    return exc if base is not None and isinstance(exc, base) else None


def _flags_without_metavar(command) -> None:
    """Flags take no value; some typer versions show them as ``<bool>``."""
    for sub in [command, *getattr(command, "commands", {}).values()]:
        for param in sub.params:
            if getattr(param, "is_flag", False):
                param.metavar = ""
        made = sub.get_help_option

        def help_option(ctx, made=made):
            option = made(ctx)
            if option is not None:
                option.metavar = ""
            return option

        sub.get_help_option = help_option


def run_app(app) -> None:
    """Run the CLI. Every error prints one line, ``error: ...``: a user error (a bad option, a bad file)
    exits 2, an interrupt 130, an OS error 3."""
    import typer

    from .errors import ContractLearnError

    command = typer.main.get_command(app)
    _flags_without_metavar(command)
    try:
        code = command.main(prog_name="contractlearn", standalone_mode=False)
    except ContractLearnError as exc:
        # escape: rich would read "[cql]" in "pip install 'contractlearn[cql]'" as markup and drop it
        console.print(f"[red]error:[/red] {escape(str(exc))}", soft_wrap=True)
        sys.exit(2)
    except (KeyboardInterrupt, typer.Abort):
        console.print("interrupted; completed stages and checkpoints are kept")
        sys.exit(130)
    except OSError as exc:  # an unwritable folder, a full disk: the environment's fault, not a bug
        where = f" {exc.filename}" if exc.filename else ""
        console.print(f"[red]error:[/red] cannot write or read{escape(where)}: {escape(exc.strerror or str(exc))}. "
                      "Files written before this point are complete and kept; nothing half-written was left.",
                      soft_wrap=True)
        sys.exit(3)
    except Exception as exc:
        if _command_line_error(exc) is None:
            raise
        ctx = getattr(exc, "ctx", None)
        if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:  # a bare command: its help
            help_text = ctx.get_help()  # typer's rich help prints itself and returns ""
            if help_text:
                print(help_text)
            sys.exit(0)
        where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        console.print(f"[red]error:[/red] {escape(exc.format_message())}{escape(where)}", soft_wrap=True)
        sys.exit(2)
    sys.exit(code if isinstance(code, int) else 0)


def choices(name: str, *values: str):
    """A command-line choice among ``values``: typer lists them in the help and refuses any other. Its
    members are strings, so they compare equal to their values."""
    from enum import Enum

    return Enum(name, {v: v for v in values}, type=str)


SYSTEM_HELP = "car, drone, pendulum, an import path pkg.module:name, a file robots.py:name, or a system card .json"


def system_option(spec: str):
    """The system a command-line spec names; a bad spec is a usage error on --system."""
    import typer

    from .systems import make_system
    try:
        return make_system(spec)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--system") from None
