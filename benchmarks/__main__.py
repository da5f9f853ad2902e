"""Run benchmark stages, each in its own process (so that its peak memory is its own), and write one
JSON file with the results and a description of the machine.

    python -m benchmarks                       # every stage, into benchmarks/results.json
    python -m benchmarks --stages mpc rollout  # some stages
    python -m benchmarks --quick               # smaller sizes, for a check that it runs

Each stage reports the median of repeated timings after warm-up, the compile (first-call) time
separately, and the process's peak resident memory. The machine is shared and noisy: compare
numbers measured side by side in one run, not across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from .stages import STAGES

ROOT = Path(__file__).resolve().parent


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
    try:
        import jax

        info.update(jax=jax.__version__, devices=[str(d) for d in jax.devices()])
    except Exception as exc:  # a description must never stop the run
        info["jax_error"] = str(exc)
    try:
        with open("/proc/meminfo") as f:
            info["mem_total_kib"] = int(f.readline().split()[1])
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        info["cpu_model"] = names[0] if names else None
    except OSError:
        pass
    return info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    p.add_argument("--stages", nargs="*", default=list(STAGES), choices=list(STAGES))
    p.add_argument("--out", type=Path, default=ROOT / "results.json")
    p.add_argument("--work", type=Path, default=ROOT / ".work", help="cache of data and models shared by stages")
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke check of the runner)")
    args = p.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    results = {"machine": machine(), "quick": args.quick, "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "stages": {}}
    if args.out.exists():
        try:
            previous = json.loads(args.out.read_text())
            if previous.get("quick") == args.quick:
                results["stages"] = previous.get("stages", {})
        except (json.JSONDecodeError, OSError):
            pass
    for name in args.stages:
        print(f"[benchmarks] {name} ...", file=sys.stderr, flush=True)
        cmd = [sys.executable, "-m", "benchmarks.stages", name, "--work", str(args.work)] + (["--quick"] if args.quick else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT.parent)
        if proc.returncode != 0:
            results["stages"][name] = {"error": proc.stderr.strip().splitlines()[-20:]}
            print(proc.stderr[-2000:], file=sys.stderr)
        else:
            results["stages"][name] = json.loads(proc.stdout.strip().splitlines()[-1])
            print(f"[benchmarks] {name}: {json.dumps(results['stages'][name])}", file=sys.stderr, flush=True)
        tmp = args.out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(results, indent=2) + "\n")
        os.replace(tmp, args.out)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
