"""One drone policy-training step, this checkout against another's code, side by side in one run.

    python -m benchmarks.step_versions --run STUDY/drone --baseline OTHER/src [--losses paper,rate] [--rounds 3]
    # benchmarks/step_versions.json

Without ``--run`` it uses the benchmarks' own drone data and model (``--work``), for this checkout alone.

Each measurement is a process of its own that imports ``contractlearn`` from one source tree and
calls ``train_policy`` as a user would, on the run folder's data and model 0. Its time per step is the
median over the chunks after the first (which compiles), from the ``progress`` callback's clock, so
the two codes are timed through the public API alone, whatever their internals. The processes take
turns: a round is every (code, mode, loss) once, so that the machine's drift falls on all of them.
Modes: ``default`` (what ``train_policy`` does on this machine), and for this checkout also
``scanned`` and ``concurrent`` (:mod:`contractlearn.step_parts`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
HERE = ROOT.parent / "src"


def worker(run: Path | None, work: Path, quick: bool, loss: str, steps: int, mode: str) -> dict:
    import contractlearn
    from contractlearn.methods import LOSSES
    from contractlearn.systems import Drone

    try:
        from contractlearn.policy_training import PolicyConfig, train_policy
    except ImportError:  # code before the training names left contraction.py
        from contractlearn.contraction import PolicyConfig, train_policy
    system = Drone()
    if run is not None:
        from contractlearn.study import RunFolder

        folder = RunFolder(run)
        ds, model = folder.load_dataset(system), folder.load_dynamics(system)
    else:
        from .stages import _drone_data, _drone_model

        ds, model = _drone_data(work, quick), _drone_model(work, quick)
    if loss == "no_contraction":
        from contractlearn.contraction import NoContraction

        objective = NoContraction()
    else:
        objective = LOSSES[loss].objective
    config = PolicyConfig(objective=objective, steps=steps, log_every=20, checkpoint_every=10**9)
    marks: list[tuple[int, float]] = []
    extra = {} if mode == "default" else {"concurrent": mode == "concurrent"}
    result = train_policy(system, model, ds.states, config, progress=lambda s, t, i: marks.append((s, time.perf_counter())),
                          **extra)
    per_step = [(b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(marks[1:], marks[2:])]
    return {"code": str(Path(contractlearn.__file__).parents[1]), "mode": mode, "loss": loss,
            "ms_per_step": 1e3 * statistics.median(per_step), "chunks": len(per_step),
            "final_L_tr": result.log[-1].get("L_tr")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.step_versions", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, default=None, help="a drone study's system folder (STUDY/drone)")
    p.add_argument("--baseline", type=Path, default=None, help="another checkout's src folder (needs --run)")
    p.add_argument("--losses", default="paper,rate")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="a check that it runs: 60 steps, one round, the paper loss")
    p.add_argument("--work", type=Path, default=ROOT / ".work")
    p.add_argument("--out", type=Path, default=ROOT / "step_versions.json")
    p.add_argument("--worker", nargs=3, metavar=("SRC", "LOSS", "MODE"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.quick:
        a.steps, a.rounds, a.losses = 60, 1, "paper"
    if a.worker:
        print(json.dumps(worker(a.run, a.work, a.quick, a.worker[1], a.steps, a.worker[2])), flush=True)
        return 0
    if a.baseline is not None and a.run is None:
        p.error("--baseline needs --run: the other code reads the data and model from a run folder")

    from .__main__ import machine

    runs = [(HERE, loss, mode) for loss in a.losses.split(",") for mode in ("scanned", "concurrent")]
    if a.baseline is not None:
        runs += [(a.baseline.resolve(), loss, "default") for loss in a.losses.split(",") if loss != "no_contraction"]
    samples: dict[str, list[float]] = {}
    for r in range(a.rounds):
        for src, loss, mode in runs:
            env = {**os.environ, "PYTHONPATH": str(src)}
            where = ["--run", str(a.run)] if a.run is not None else ["--work", str(a.work)]
            out = subprocess.run([sys.executable, "-m", "benchmarks.step_versions", *where, "--steps", str(a.steps),
                                  *(["--quick"] if a.quick else []), "--worker", str(src), loss, mode],
                                 env=env, cwd=ROOT.parent, capture_output=True, text=True)
            if out.returncode:
                raise SystemExit(f"{src} {loss} {mode} failed:\n{out.stderr[-3000:]}")
            line = json.loads(out.stdout.strip().splitlines()[-1])
            key = f"{'this' if src == HERE else 'baseline'} {mode} {loss}"
            samples.setdefault(key, []).append(line["ms_per_step"])
            print(f"round {r}: {key}: {line['ms_per_step']:.1f} ms/step", flush=True)
    medians = {k: statistics.median(v) for k, v in samples.items()}
    # the machine's speed drifts by whole factors within a run: a ratio within one round (runs minutes
    # apart) is steadier than a ratio of medians
    paired = {}
    for key, values in samples.items():
        loss = key.rsplit(" ", 1)[1]
        ref = samples.get(f"this scanned {loss}")
        if ref is not None and key != f"this scanned {loss}":
            paired[f"{key} / this scanned {loss}"] = statistics.median(v / r for v, r in zip(values, ref))
    from contractlearn._io import write_json

    write_json(a.out, {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                       "command": "python -m benchmarks.step_versions " + " ".join(argv or sys.argv[1:]),
                       "baseline": None if a.baseline is None else str(a.baseline), "steps": a.steps,
                       "ms_per_step": samples, "median_ms_per_step": medians,
                       "median_ratio_within_a_round": paired})
    print(json.dumps({"median_ms_per_step": medians, "median_ratio_within_a_round": paired}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
