"""XLA:CPU settings that train.py, evaluate.py and the tests make before JAX starts its backends.

1. `--xla_cpu_multi_thread_eigen=false`, a workaround for a jaxlib 0.10.2 hang: long batched MJX rollouts on a
   CPU have stopped with every thread asleep and the caller waiting forever (README, "On a CPU"). Without
   Eigen's intra-op thread pool this is much rarer.
2. `--xla_cpu_use_fusion_emitters=false`: XLA:CPU's fusion emitters put MJX's body-tree kinematics of a single
   long chain (the Franka arm) into a few loop fusions that recompute each parent's pose for every child
   element. `mjx.kinematics` of 8 Franka worlds took 1,032 ms with them and 2.98 ms without (2-core CPU, jaxlib
   0.10.2), and its compilation 20.8 s instead of 9.4 s; the ALOHA chains were not affected (3.2 ms).
   An XLA_FLAGS entry that jaxlib does not know aborts the process, so this one is added only where every
   jaxlib library that parses XLA_FLAGS names it.

Both flags concern the CPU backend only; GPU programs are unaffected. A value the user already set wins.
"""

from __future__ import annotations

import functools
import glob
import mmap
import os
from typing import MutableMapping

EIGEN_FLAG = "--xla_cpu_multi_thread_eigen"
FUSION_FLAG = "--xla_cpu_use_fusion_emitters"
FLAGS = ((EIGEN_FLAG, "false"), (FUSION_FLAG, "false"))


@functools.lru_cache(maxsize=None)
def flag_known(flag: str) -> bool:
    """Whether the installed jaxlib parses `flag` (searched for in the libraries that parse XLA_FLAGS: those
    that also name the Eigen flag, which every jaxlib since 0.4 has)."""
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
