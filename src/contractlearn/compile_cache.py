"""JAX's persistent compilation cache, for the command-line tool.

Most of a quick study's time is XLA compiling several hundred programs (BENCHMARKS.md). With JAX's
cache on disk, a second run on the same machine (a new folder, a new seed, a new data set of the same
shapes) loads them instead: the quick study took 208 s with an empty cache and 112 s with a full one,
with every result the same to the last digit. The first run on a machine gains nothing.

``contractlearn`` turns it on for itself and for the worker processes it spawns (they inherit the
environment). The library does not: importing it changes no cache setting.

* ``CONTRACTLEARN_XLA_CACHE=DIR`` puts the cache in DIR; ``CONTRACTLEARN_XLA_CACHE=off`` turns it off.
* A ``JAX_COMPILATION_CACHE_DIR`` already set is left as it is.
* The default is ``$XDG_CACHE_HOME/contractlearn/xla`` (``~/.cache/contractlearn/xla``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Mapping

OFF = ("0", "off", "no", "false", "")


def cache_dir(environ: Mapping[str, str] = os.environ) -> Path | None:
    """Where the CLI's compiled programs go under ``environ``, or None when the cache is turned off."""
    chosen = environ.get("CONTRACTLEARN_XLA_CACHE")
    if chosen is not None:
        return None if chosen.strip().lower() in OFF else Path(chosen).expanduser()
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(environ["JAX_COMPILATION_CACHE_DIR"])
    base = environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "contractlearn" / "xla"


def enable() -> Path | None:
    """Turn the cache on for this process and the processes it spawns; returns its folder, or None.

    JAX reads the two variables when it loads, so that a command that never needs JAX (``--help``)
    does not load it here."""
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run uncached rather than fail
        return None
    # most of the study's programs compile in well under JAX's default threshold of 1 s, and together
    # they are most of its compile time
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(path)
    min_s = os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    if "jax" in sys.modules:  # loaded already: the variables came too late
        jax = sys.modules["jax"]
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_s))
    return path
