"""The CLIs' persistent compilation cache: a second process loads a program the first one compiled."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from ditjax import compile_cache

ROOT = Path(__file__).resolve().parents[1]

# One process: enable the cache (from DITJAX_COMPILE_CACHE), compile one program, print the cache hits.
_PROBE = """
import jax, jax.numpy as jnp
from ditjax import compile_cache
hits = []
jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
folder = compile_cache.enable(min_compile_s=0)
print(folder, float(jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))).sum()), len(hits))
"""


def _probe(env):
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    folder, value, hits = out.stdout.split()
    return folder, float(value), int(hits)


def test_second_process_loads_the_compiled_program(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(DITJAX_COMPILE_CACHE=str(tmp_path / "xla"), PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    folder, first_value, first_hits = _probe(env)
    assert Path(folder) == tmp_path / "xla" and first_hits == 0
    assert any((tmp_path / "xla").iterdir()), "the first process stored nothing"
    _, second_value, second_hits = _probe(env)
    assert second_hits >= 1 and second_value == first_value
    _, _, hits_off = _probe({**env, "DITJAX_COMPILE_CACHE": "off"})
    assert hits_off == 0


def test_off_and_an_existing_jax_setting(tmp_path, monkeypatch):
    monkeypatch.delenv("DITJAX_COMPILE_CACHE", raising=False)
    before = jax.config.jax_compilation_cache_dir
    assert compile_cache.enable("off") is None
    assert jax.config.jax_compilation_cache_dir == before
    if before:  # the test session's own cache (conftest) is the user's setting: kept, not replaced
        assert compile_cache.enable() == Path(before)
        assert jax.config.jax_compilation_cache_dir == before
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    assert compile_cache.enable(blocked / "xla") is None   # reported, and the job goes on uncached
    assert jax.config.jax_compilation_cache_dir == before


@pytest.mark.parametrize("cli", ["train.py", "evaluate.py"])
def test_clis_take_the_flag(cli):
    out = subprocess.run([sys.executable, cli, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "--compile-cache" in out.stdout
