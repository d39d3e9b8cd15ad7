"""Test-session settings: a persistent XLA compilation cache, so identical programs compile once per machine."""

import collections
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

# The suite's longest files, longest first (seconds on a 2-core machine, benchmarks/RESULTS.md, twenty-fifth
# session). With `--dist loadfile --no-loadscope-reorder` (.ci/run) xdist hands files to its two workers in
# collection order; its default order, most tests first, started these last, and one worker ran on alone.
LONGEST_FILES = ("test_aloha_tasks.py", "test_rollout.py", "test_evaluate_cli.py", "test_train.py",
                 "test_experts.py", "test_franka.py")


def pytest_collection_modifyitems(config, items):
    """The longest files first, then the others with the most tests first (xdist's own heuristic); each file's
    tests keep their order."""
    per_file = collections.Counter(item.path.name for item in items)
    rank = {name: i for i, name in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: (rank.get(item.path.name, len(rank)), -per_file[item.path.name]))
