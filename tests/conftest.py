"""Test-session settings: a persistent XLA compilation cache, so identical programs compile once per machine."""

import os
import tempfile

import jax

_CACHE = os.environ.get("DITJAX_TEST_JIT_CACHE", os.path.join(tempfile.gettempdir(), "ditjax_jit_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
