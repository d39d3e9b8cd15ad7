"""XLA:CPU settings that train.py, evaluate.py and the tests make before JAX starts its backends.

1. `--xla_cpu_multi_thread_eigen=false`, a workaround for a jaxlib 0.10.2 hang: long batched MJX rollouts on a
   CPU have stopped with every thread asleep and the caller waiting forever (README, "On a CPU"). Without
   Eigen's intra-op thread pool this is much rarer.
2. `--xla_cpu_use_fusion_emitters=false`: XLA:CPU's fusion emitters put MJX's body-tree kinematics of a single
   long chain (the Franka arm) into a few loop fusions that recompute each parent's pose for every child
   element. `mjx.kinematics` of 8 Franka worlds took 1,032 ms with them and 2.98 ms without (2-core CPU, jaxlib
   0.10.2), and its compilation 20.8 s instead of 9.4 s; the ALOHA chains were not affected (3.2 ms).
   An XLA_FLAGS entry that jaxlib does not know aborts the process, so this one is added only where a child
   process started JAX's backends with it (`flag_known`). Finding the flag's name in jaxlib's libraries is not
   enough: the GPU image's jaxlib 0.11 names it and still aborts on it ("Unknown flag in XLA_FLAGS").

Both flags concern the CPU backend only; GPU programs are unaffected. A value the user already set wins.
"""

from __future__ import annotations

import functools
import glob
import json
import mmap
import os
import subprocess
import sys
from typing import MutableMapping

EIGEN_FLAG = "--xla_cpu_multi_thread_eigen"
FUSION_FLAG = "--xla_cpu_use_fusion_emitters"
FLAGS = ((EIGEN_FLAG, "false"), (FUSION_FLAG, "false"))


def _named_in_jaxlib(flag: str) -> bool:
    """Whether every library that parses XLA_FLAGS (those that also name the Eigen flag, which every jaxlib
    since 0.4 has) contains the flag's name: a cheap first filter; a library may name a flag it no longer
    accepts."""
    import jaxlib
    roots = [os.path.dirname(jaxlib.__file__)]
    try:
        import jax_plugins
        roots += list(jax_plugins.__path__)
    except ImportError:
        pass
    parsers, name, eigen = 0, flag.lstrip("-").encode(), EIGEN_FLAG.lstrip("-").encode()
    for root in roots:
        for path in glob.glob(os.path.join(root, "**", "*.so"), recursive=True):
            if os.path.getsize(path) == 0:
                continue
            with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(eigen) < 0:
                    continue
                parsers += 1
                if m.find(name) < 0:
                    return False
    return parsers > 0


def _installation_key() -> str:
    """jaxlib's version and every installed JAX plugin's distribution and version: what decides which flags
    parse."""
    from importlib import metadata
    names = sorted(d.metadata["Name"] or "" for d in metadata.distributions()
                   if (d.metadata["Name"] or "").lower().replace("_", "-").startswith(("jaxlib", "jax-cuda", "jax-rocm",
                                                                                        "libtpu")))
    return ";".join(f"{n}=={metadata.version(n)}" for n in names) + f";{sys.executable}"


def _cache_path() -> str:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "ditjax", "xla_flags.json")


def _probe(flag: str, timeout_s: float = 300.0) -> tuple[bool, bool]:
    """Start JAX's backends in a child process with `flag` set (and the caller's other XLA_FLAGS). Returns
    (accepted, certain): a clean exit accepts the flag, an abort naming it as unknown rejects it; any other
    failure (a timeout, a GPU busy or out of memory) rejects it for now without being certain. The child
    takes no GPU memory up front, so it can run beside a process that holds the card."""
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flag}=false".strip()
    try:
        r = subprocess.run([sys.executable, "-c", "import jax; jax.devices(); import jax.numpy as j; j.zeros(1)"],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired):
        return False, False
    if r.returncode == 0:
        return True, True
    return False, b"Unknown flag" in r.stderr and flag.lstrip("-").encode() in r.stderr


@functools.lru_cache(maxsize=None)
def flag_known(flag: str) -> bool:
    """Whether the installed jaxlib accepts `flag` in XLA_FLAGS: its name is in jaxlib's libraries and a child
    process started JAX's backends with it. A certain answer (see `_probe`) is cached per installation (jaxlib
    and plugin versions, interpreter) in ~/.cache/ditjax/xla_flags.json, so the child runs once per machine and
    environment; a cache that cannot be read or written only costs the child again."""
    if not _named_in_jaxlib(flag):
        return False
    path, key = _cache_path(), f"{_installation_key()}|{flag}"
    try:
        with open(path) as f:
            cache = json.load(f)
        if not isinstance(cache, dict):
            cache = {}
    except (OSError, ValueError):
        cache = {}
    if isinstance(cache.get(key), bool):
        return cache[key]
    ok, certain = _probe(flag)
    if not certain:            # not cached: the next process asks again
        return ok
    cache[key] = ok
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            json.dump(cache, f, indent=1, sort_keys=True)
        os.replace(tmp, path)
    except OSError:
        pass
    return ok


def set_cpu_flags(environ: MutableMapping[str, str] = os.environ, known=flag_known) -> list[str]:
    """Add each of FLAGS to XLA_FLAGS unless the flag is already there (the user's choice wins) or, for all but
    the Eigen flag, jaxlib does not know it. Returns the flags added.

    It takes effect only if called before JAX initialises a backend (the first array or compilation), which
    importing ditjax does not do.
    """
    flags, added = environ.get("XLA_FLAGS", ""), []
    for flag, value in FLAGS:
        if flag in flags or (flag != EIGEN_FLAG and not known(flag)):
            continue
        flags = f"{flags} {flag}={value}".strip()
        added.append(flag)
    environ["XLA_FLAGS"] = flags
    return added
