"""A persistent XLA compilation cache for the command-line jobs.

A `dit_release` rollout or training step takes minutes to compile on a GPU (autotuning included), and
`evaluate.py` / `train.py` compile the same programs again on every run. With the cache on, a program whose
HLO, backend and flags are unchanged loads from disk instead. The cache holds XLA executables only (no
Python objects) and JAX checks its key against the program, so a stale entry is never used.

Where: `--compile-cache DIR` on the CLIs, else the environment variable DITJAX_COMPILE_CACHE, else
`$XDG_CACHE_HOME/ditjax/xla` (`~/.cache/ditjax/xla`). "off" turns it off. A cache directory the user already
gave JAX (`JAX_COMPILATION_CACHE_DIR` or `jax.config`) is kept as it is.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import jax

OFF = ("off", "none", "0", "false")


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ditjax" / "xla"


def enable(path: str | os.PathLike | None = None, *, min_compile_s: float = 1.0) -> Path | None:
    """Turn the cache on (before the first compilation); returns its folder, or None when off.

    path: a folder, "off", or None for DITJAX_COMPILE_CACHE / the default. Programs that compiled in less than
    `min_compile_s` are not stored. A folder that cannot be created is reported and the job runs uncached.
    """
    configured = jax.config.jax_compilation_cache_dir
    spec = path if path is not None else os.environ.get("DITJAX_COMPILE_CACHE")
    if spec is None and configured:
        return Path(configured)               # the user's own JAX setting wins over our default
    spec = default_dir() if spec is None else spec
    if str(spec).strip().lower() in OFF:
        return None
    folder = Path(spec).expanduser()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"compile cache: cannot create {folder} ({e}); compiling without a cache", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    return folder
