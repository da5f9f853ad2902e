"""Wall time of the whole study, recorded: ``python -m benchmarks.study [--quick] [--system all] [--seeds K]``.

Runs ``contractlearn reproduce`` in a fresh output folder and appends its wall time, the per-stage
timings from metrics.json and the machine to ``benchmarks/study_times.json``.

``--xla-cache`` picks the state of JAX's compilation cache (:mod:`contractlearn.compile_cache`):
``cold`` (the default) gives the run a new, empty cache, as on a machine that never ran the tool;
``warm`` uses the user's cache as it is; ``off`` turns it off. The entry records which, and how many
compiled programs the cache held before the run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .__main__ import machine

ROOT = Path(__file__).resolve().parent

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--system", default="all")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=Path, default=None, help="study folder (default: a fresh temporary one)")
    p.add_argument("--workers", type=int, default=None, help="passed to reproduce (default: its own)")
    p.add_argument("--seeds", type=int, default=1, help="passed to reproduce: full replicates, seeds 0 onwards")
    p.add_argument("--baselines", default=None, help="passed to reproduce (default: its own)")
    p.add_argument("--scenarios", default=None, help="passed to reproduce (default: its own)")
    p.add_argument("--xla-cache", choices=("cold", "warm", "off"), default="cold",
                   help="JAX's compilation cache: new and empty (default), the user's as it is, or none")
    a = p.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="study_"))
    env = dict(os.environ)
    if a.xla_cache != "warm":
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        env["CONTRACTLEARN_XLA_CACHE"] = tempfile.mkdtemp(prefix="xla_cache_") if a.xla_cache == "cold" else "off"
    from contractlearn.compile_cache import cache_dir

    cache = cache_dir(env)
    cached_before = len(list(cache.glob("*"))) if cache is not None and cache.exists() else 0
    cmd = [sys.executable, "-c", "from contractlearn.cli import main; main()", "reproduce", "--system", a.system,
           "--out", str(out)] + (["--quick"] if a.quick else []) + (
        ["--workers", str(a.workers)] if a.workers else []) + (["--seeds", str(a.seeds)] if a.seeds > 1 else []) + [
        arg for name in ("baselines", "scenarios") if getattr(a, name) is not None
        for arg in (f"--{name}", getattr(a, name))]
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, env=env).returncode
    wall = time.perf_counter() - t0
    entry = {"command": " ".join(["contractlearn", *cmd[3:]]), "returncode": rc, "wall_s": wall,
             "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine(),
             "xla_cache": {"state": a.xla_cache, "programs_before": cached_before}}
    if os.environ.get("XLA_FLAGS"):
        entry["xla_flags"] = os.environ["XLA_FLAGS"]
    def timings(metrics: Path) -> dict:
        doc = json.loads(metrics.read_text())
        systems = doc.get("systems", {doc.get("system", a.system): doc})
        return {name: s.get("timings_s", {}) for name, s in systems.items()}

    if a.seeds > 1:  # each replicate's stages, by seed
        entry["timings_s"] = {f"seed_{k}": timings(out / f"seed_{k}" / "metrics.json") for k in range(a.seeds)
                              if (out / f"seed_{k}" / "metrics.json").exists()}
    elif (out / "metrics.json").exists():
        entry["timings_s"] = timings(out / "metrics.json")
    if (out / "timeline.json").exists():  # when each job started and ended, seconds from the study's start
        jobs = json.loads((out / "timeline.json").read_text())["jobs"]
        entry["timeline_s"] = {k: [round(v.get("start_s", -1), 1), round(v.get("end_s", -1), 1)] for k, v in jobs.items()}
    path = ROOT / "study_times.json"
    history = json.loads(path.read_text()) if path.exists() else []
    path.write_text(json.dumps(history + [entry], indent=2) + "\n")
    print(json.dumps({"wall_s": wall, "returncode": rc}))
