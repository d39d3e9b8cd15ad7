"""Test-session settings: a persistent XLA compilation cache, so identical programs compile once per machine."""

import os
import tempfile

# XLA:CPU of jaxlib 0.10.2 deadlocked (every thread idle, load 0) in batched MJX expert rollouts: aloha_sushi_cut
# at 50 worlds, and once aloha_transfer_cube's 200-seed rollout in 50-world chunks on an idle 2-core machine.
# Without Eigen's intra-op thread pool it has not happened. Set before jax starts its CPU backend.
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

import jax  # noqa: E402

_CACHE = os.environ.get("DITJAX_TEST_JIT_CACHE", os.path.join(tempfile.gettempdir(), "ditjax_jit_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
