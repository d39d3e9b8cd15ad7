"""Test-session settings: a persistent XLA compilation cache, so identical programs compile once per machine."""

import os
import tempfile

# XLA:CPU of jaxlib 0.10.2 deadlocks now and then (every thread idle, load 0) in batched MJX expert rollouts.
# Without Eigen's intra-op thread pool it is rarer; the long rollouts also run in watched child processes
# (tests/isolated.py). Without the CPU fusion emitters the Franka physics is about 100x faster (ditjax/xla_cpu.py).
# Set before jax starts its CPU backend.
from ditjax.xla_cpu import set_cpu_flags

set_cpu_flags()

import jax  # noqa: E402

_CACHE = os.environ.get("DITJAX_TEST_JIT_CACHE", os.path.join(tempfile.gettempdir(), "ditjax_jit_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
