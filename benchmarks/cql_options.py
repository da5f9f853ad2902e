"""CQL's gradient steps per second under d3rlpy's and torch's own options, each in its own process,
side by side in one run: the study's setting (one torch thread, eager), d3rlpy's ``compile_graph``
(torch.compile), two torch threads (what a worker could use while the other is idle), and other batch
sizes (which change the algorithm; samples per second shown beside steps per second).

    python -m benchmarks.cql_options [--steps 300] [--run STUDY/pendulum]   # benchmarks/cql_options.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VARIANTS = {
    "study": {},  # one torch thread, eager, batch 256
    "compile_graph": {"compile_graph": True},
    "2 threads": {"threads": 2},
    "batch 128": {"batch_size": 128},
    "batch 512": {"batch_size": 512},
}


def one(run: Path, steps: int, warmup: int, threads: int = 1, compile_graph: bool = False,
        batch_size: int = 256) -> dict:
    """Steps per second of CQL on ``run``'s data, after ``warmup`` steps, in this process."""
    import dataclasses

    from contractlearn.offline_rl import CQLConfig, _algo_config, _import, to_mdp_dataset
    from contractlearn.study import RunFolder

    d3rlpy, torch = _import()  # sets one thread, as the study does
    torch.set_num_threads(threads)
    folder = RunFolder(run)
    system = folder.load_system()
    data = folder.load_dataset(system)
    d3rlpy.seed(0)
    cfg = dataclasses.replace(_algo_config(system, CQLConfig(batch_size=batch_size)), compile_graph=compile_graph)
    algo = cfg.create(device="cpu:0")
    dataset = to_mdp_dataset(data, system)
    marks: list[float] = []

    def callback(_algo, epoch, step):
        marks.append(time.perf_counter())

    t0 = time.perf_counter()
    algo.fit(dataset, n_steps=warmup + steps, n_steps_per_epoch=warmup + steps, show_progress=False,
             logger_adapter=d3rlpy.logging.NoopAdapterFactory(), callback=callback, save_interval=10**9)
    per_step = [b - a for a, b in zip(marks[warmup:-1], marks[warmup + 1:])]
    rate = 1.0 / statistics.median(per_step)
    return {"steps_per_s": rate, "samples_per_s": rate * batch_size, "first_steps_s": marks[warmup] - t0,
            "threads": threads, "compile_graph": compile_graph, "batch_size": batch_size}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.cql_options", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a study's system folder (STUDY/SYSTEM): its data")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--out", type=Path, default=ROOT / "cql_options.json")
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # a child process: one variant, JSON on stdout
    a = p.parse_args(argv)
    if a.one is not None:
        print(json.dumps(one(a.run, a.steps, a.warmup, **VARIANTS[a.one])))
        return 0
    from .__main__ import machine

    result = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M:%S"), "run": str(a.run),
              "steps": a.steps, "warmup": a.warmup, "variants": {}}
    for name in a.variants.split(","):
        child = subprocess.run([sys.executable, "-m", "benchmarks.cql_options", "--run", str(a.run), "--steps",
                                str(a.steps), "--warmup", str(a.warmup), "--one", name],
                               capture_output=True, text=True)
        if child.returncode != 0:
            result["variants"][name] = {"error": child.stderr.strip().splitlines()[-1:]}
        else:
            result["variants"][name] = json.loads(child.stdout.strip().splitlines()[-1])
        print(json.dumps({name: result["variants"][name]}), flush=True)
    base = result["variants"].get(next(iter(VARIANTS)), {}).get("steps_per_s")
    for v in result["variants"].values():
        if base and "steps_per_s" in v:
            v["speedup_over_study"] = v["steps_per_s"] / base
    from contractlearn._io import write_json

    write_json(a.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
