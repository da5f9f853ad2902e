"""The command line as a newcomer meets it: every documented command and flag exists, help needs no JAX,
every error is one line, and a settings file sets the policy's fields."""

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import typer

from contractlearn.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
COMMAND = typer.main.get_command(app)


def _documented_commands():
    """Every ``contractlearn ...`` line in a fenced block of the README and docs/, and every inline
    `contractlearn ...` span, with its place."""
    found = []
    for doc in DOCS:
        fenced, pending = False, None
        for number, line in enumerate(doc.read_text().splitlines(), 1):
            if not fenced:
                found += [(f"{doc.name}:{number}", span) for span in re.findall(r"`(contractlearn [^`]+)`", line)]
            if line.lstrip().startswith("```"):
                fenced, pending = not fenced, None
                continue
            text = line.strip().split("  #")[0].split(" # ")[0].strip()
            if pending is not None:  # a line continued by a backslash
                pending = (pending[0], pending[1] + " " + text.rstrip("\\"))
            elif fenced and text.startswith("contractlearn "):
                pending = (f"{doc.name}:{number}", text.rstrip("\\"))
            if pending is not None and not text.endswith("\\"):
                found.append(pending)
                pending = None
    return found


def _options(tokens):
    """The ``--flag`` tokens of a documented line, with ``[...]`` and ``{a,b}`` placeholders opened up."""
    flat = " ".join(tokens).replace("[", " ").replace("]", " ")
    return sorted({t.split("=")[0] for t in flat.split() if t.startswith("--")})


def test_every_documented_command_and_flag_exists():
    documented = _documented_commands()
    assert len(documented) >= 20  # the README's and byo.md's commands are found
    missing = []
    for where, line in documented:
        tokens = shlex.split(line.replace("|", " "))[1:]
        if tokens[0].startswith("--"):  # contractlearn --version
            sub = COMMAND
        else:
            sub = COMMAND.commands.get(tokens[0])
            if sub is None:
                missing.append(f"{where}: no command {tokens[0]!r}")
                continue
        names = {n for p in sub.params for n in (*p.opts, *p.secondary_opts)} | {"--help"}
        missing += [f"{where}: `{tokens[0]}` has no {flag}" for flag in _options(tokens) if flag not in names]
    assert not missing, "\n".join(missing)


def _run(*args):
    return subprocess.run([sys.executable, "-m", "contractlearn.cli", *args], capture_output=True, text=True,
                          timeout=120)


def test_help_loads_no_jax_and_version_prints():
    probe = subprocess.run([sys.executable, "-c", "import sys, contractlearn.cli; print('jax' in sys.modules)"],
                           capture_output=True, text=True, timeout=120)
    assert probe.stdout.strip() == "False", probe.stderr
    from contractlearn import __version__

    assert _run("--version").stdout.strip() == f"contractlearn {__version__}"


@pytest.mark.parametrize("args, message", [
    (["export", "--run", "x", "--format", "bad"], "'bad' is not one of"),
    (["reproduce", "--methods", "contraction,mpc"], "mpc goes in --baselines, not here"),
    (["reproduce", "--verify-boxes", "10"], "--verify-boxes needs --verify"),
    (["export", "--bogus"], "No such option: --bogus"),
    (["certify"], "Missing option '--run'"),
    (["export", "--run", "no/such/folder"], "no/such/folder: no such folder; expected a system folder"),
])
def test_every_error_is_one_line_and_exits_2(args, message):
    result = _run(*args)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert message in lines[0]


def test_flags_show_no_value_in_help():
    result = _run("reproduce", "--help")
    assert result.returncode == 0 and "--quick" in result.stdout and "<bool>" not in result.stdout


def test_a_settings_file_sets_the_policys_fields_and_refuses_what_is_not_one(tmp_path):
    from contractlearn.cli import _settings_file
    from contractlearn.contraction import PolicyConfig, RateLoss
    from contractlearn.errors import InputError

    base = PolicyConfig(objective=RateLoss(), seed=3)
    path = tmp_path / "policy.json"
    path.write_text(json.dumps({"alpha": 2.0, "k": 25, "metric_constant": True, "objective": {"margin": 0.12}}))
    cfg = _settings_file(path, base, tracking="mean")
    assert (cfg.alpha, cfg.k, cfg.metric_constant, cfg.tracking, cfg.seed) == (2.0, 25, True, "mean", 3)
    assert cfg.objective == RateLoss(margin=0.12)
    # a run's own config.json is a settings file
    path.write_text(json.dumps(cfg.to_json()))
    assert _settings_file(path, base) == cfg
    for doc, field in (({"alpah": 2.0}, "alpah"), ({"objective": {"kind": "paper"}}, "objective")):
        path.write_text(json.dumps(doc))
        with pytest.raises(InputError, match=re.escape(f"field {field!r}")):
            _settings_file(path, base)


def test_the_package_shows_its_api_and_nothing_else():
    import contractlearn

    assert set(dir(contractlearn)) == set(contractlearn.__all__)
    assert not {"jax", "os", "scipy", "threadpool_limits", "make_system", "sample_ball"} & set(dir(contractlearn))
    # the function and the module keep apart: certify_policy is the function, contractlearn.certify the module
    import contractlearn.certify as module

    assert contractlearn.certify_policy is module.certify_policy and callable(contractlearn.certify_policy)


@pytest.mark.slow  # about 100 s: data, a model and a policy at the README's sizes
def test_the_readmes_python_quick_start_runs_and_its_policy_stabilises(tmp_path):
    text = (ROOT / "README.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "'stabilized_fraction': 1.0" in result.stdout


def test_commands_take_the_policies_the_folder_holds_and_errors_list_them(tmp_path):
    from contractlearn.errors import InputError
    from contractlearn.study import RunFolder

    study = tmp_path / "study"
    run = study / "car"
    for name, metric in (("contraction", {"width": 8}), ("no_contraction", None)):
        (run / f"policy_{name}_0").mkdir(parents=True)
        (run / f"policy_{name}_0" / "policy.json").write_text(json.dumps({"kind": "policy", "metric": metric}))
    (run / "system.json").write_text(json.dumps({"spec": "car", "card": {}}))
    folder = RunFolder(run)
    assert folder.policies() == ("contraction", "no_contraction")
    assert folder.policies(with_metric=True) == ("contraction",)
    # without the rate variant, the first policy held (with a metric, where the command needs one)
    assert folder.default_policy("export") == "contraction" == folder.default_policy("verify", with_metric=True)
    with pytest.raises(InputError, match=r"holds no policy_contraction_rate_0/ for `export --method contraction_rate`; "
                                         r"its policies are contraction, no_contraction\. To train it here: "
                                         r"contractlearn train --method contraction_rate --dynamics .*dynamics_0"):
        folder.require_policy("contraction_rate", "export")
    with pytest.raises(InputError, match="no_contraction has no contraction metric for `verify`; the policies with "
                                         "one are contraction"):
        folder.require_policy("no_contraction", "verify", with_metric=True)
    with pytest.raises(InputError, match=r"is a study folder, not one system's; pass one of its systems: .*study/car"):
        RunFolder(study).default_policy("certify", with_metric=True)


def test_a_policy_is_verified_and_certified_on_the_model_its_header_names(tmp_path):
    from contractlearn.checkpoint import FORMAT_VERSION
    from contractlearn.errors import InputError
    from contractlearn.study import RunFolder

    run = tmp_path / "car"
    for name, model in (("contraction", None), ("contraction_verifiable", "verifiable")):
        folder = run / f"policy_{name}_0"
        folder.mkdir(parents=True)
        header = {"kind": "policy", "format_version": FORMAT_VERSION, "metric": {"width": 8}}
        (folder / "policy.json").write_text(json.dumps(header | ({"model": model} if model else {})))
        (folder / "policy.eqx").write_bytes(b"")
    folder = RunFolder(run)
    assert folder.model_of("contraction") == 0  # a header without the field: model 0, as before it existed
    with pytest.raises(InputError, match=r"policy_contraction_verifiable_0/policy\.json: field 'model': names "
                                         r"'verifiable', the model it was trained on, but .*dynamics_verifiable does not exist"):
        folder.model_of("contraction_verifiable")
    (run / "dynamics_verifiable").mkdir()
    assert folder.model_of("contraction_verifiable") == "verifiable"
    assert folder.dynamics(folder.model_of("contraction_verifiable")) == run / "dynamics_verifiable"
