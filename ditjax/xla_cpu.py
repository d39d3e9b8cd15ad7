"""A workaround for an XLA:CPU hang of jaxlib 0.10.2, set by train.py, evaluate.py and the tests before JAX
starts its backends.

Long batched MJX rollouts on a CPU have stopped with every thread asleep and the caller waiting forever
(README, "On a CPU"). Without Eigen's intra-op thread pool, `--xla_cpu_multi_thread_eigen=false`, this is much
rarer. The flag only concerns the CPU backend; GPU programs are unaffected.
"""

from __future__ import annotations

import os
from typing import MutableMapping

FLAG = "--xla_cpu_multi_thread_eigen"


def disable_eigen_threads(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Add `FLAG=false` to XLA_FLAGS unless the flag is already there (the user's choice wins).

    Returns whether it was added. It takes effect only if called before JAX initialises a backend (the first
    array or compilation), which importing ditjax does not do.
    """
    flags = environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} {FLAG}=false".strip()
    return True
