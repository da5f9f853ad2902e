"""Wall time of the whole study, recorded: ``python -m benchmarks.study [--quick] [--system all]``.

Runs ``contractlearn reproduce`` in a fresh output folder and appends its wall time, the per-stage
timings from metrics.json and the machine to ``benchmarks/study_times.json``.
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
    a = p.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="study_"))
    cmd = [sys.executable, "-c", "from contractlearn.cli import main; main()", "reproduce", "--system", a.system,
           "--out", str(out)] + (["--quick"] if a.quick else []) + (
        ["--workers", str(a.workers)] if a.workers else [])
    t0 = time.perf_counter()
    rc = subprocess.run(cmd).returncode
    wall = time.perf_counter() - t0
    entry = {"command": " ".join(["contractlearn", *cmd[3:]]), "returncode": rc, "wall_s": wall,
             "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine()}
    if os.environ.get("XLA_FLAGS"):
        entry["xla_flags"] = os.environ["XLA_FLAGS"]
    metrics = out / "metrics.json"
    if metrics.exists():
        doc = json.loads(metrics.read_text())
        systems = doc.get("systems", {doc.get("system", a.system): doc})
        entry["timings_s"] = {name: s.get("timings_s", {}) for name, s in systems.items()}
    path = ROOT / "study_times.json"
    history = json.loads(path.read_text()) if path.exists() else []
    path.write_text(json.dumps(history + [entry], indent=2) + "\n")
    print(json.dumps({"wall_s": wall, "returncode": rc}))
