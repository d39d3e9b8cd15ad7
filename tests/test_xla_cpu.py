"""XLA:CPU flags: each is added once, a user's own setting is kept, and a flag jaxlib does not accept (its name absent
from its libraries, or a child process that started JAX with it aborted) is left out."""

import json

from ditjax import xla_cpu
from ditjax.xla_cpu import EIGEN_FLAG, FUSION_FLAG, flag_known, set_cpu_flags

BOTH = f"{EIGEN_FLAG}=false {FUSION_FLAG}=false"


def known(flag):
    return True


def test_flags_added_to_empty_and_existing_flags():
    env = {}
    assert set_cpu_flags(env, known) == [EIGEN_FLAG, FUSION_FLAG] and env["XLA_FLAGS"] == BOTH
    assert set_cpu_flags(env, known) == [] and env["XLA_FLAGS"] == BOTH   # idempotent
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    assert set_cpu_flags(env, known) == [EIGEN_FLAG, FUSION_FLAG]
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {BOTH}"


def test_users_own_setting_wins():
    env = {"XLA_FLAGS": f"{EIGEN_FLAG}=true {FUSION_FLAG}=true --xla_force_host_platform_device_count=2"}
    assert set_cpu_flags(env, known) == []
    assert env["XLA_FLAGS"] == f"{EIGEN_FLAG}=true {FUSION_FLAG}=true --xla_force_host_platform_device_count=2"


def test_a_flag_jaxlib_does_not_know_is_left_out(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))   # the probe's answers go to a cache of this test's own
    xla_cpu.flag_known.cache_clear()
    env = {}
    assert set_cpu_flags(env, lambda flag: False) == [EIGEN_FLAG] and env["XLA_FLAGS"] == f"{EIGEN_FLAG}=false"
    assert flag_known(EIGEN_FLAG) and not flag_known("--xla_cpu_no_such_flag_in_any_jaxlib")


def test_probe_starts_jax_with_the_flag_and_rejects_an_unknown_one():
    # the probe, not the name search, is what catches a flag jaxlib names but no longer accepts (jaxlib 0.11)
    assert xla_cpu._probe(EIGEN_FLAG) == (True, True)
    assert xla_cpu._probe("--xla_cpu_no_such_flag_in_any_jaxlib") == (False, True)   # aborted naming it: certain


def test_probe_answer_is_cached_per_installation(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(xla_cpu, "_named_in_jaxlib", lambda flag: True)
    monkeypatch.setattr(xla_cpu, "_probe", lambda flag: calls.append(flag) or (flag == EIGEN_FLAG, True))
    try:
        xla_cpu.flag_known.cache_clear()
        assert flag_known(EIGEN_FLAG) and not flag_known(FUSION_FLAG) and len(calls) == 2
        xla_cpu.flag_known.cache_clear()                     # a new process: read from the file, no child
        assert flag_known(EIGEN_FLAG) and not flag_known(FUSION_FLAG) and len(calls) == 2
        cache = json.loads((tmp_path / "ditjax" / "xla_flags.json").read_text())
        assert sorted(cache.values()) == [False, True]
        (tmp_path / "ditjax" / "xla_flags.json").write_text("[not json")   # a damaged cache costs a child again
        xla_cpu.flag_known.cache_clear()
        assert flag_known(EIGEN_FLAG) and len(calls) == 3
    finally:
        xla_cpu.flag_known.cache_clear()


def test_an_uncertain_probe_is_not_cached(tmp_path, monkeypatch):
    # a child that failed for another reason (timeout, a busy GPU) says no for now, and the next process asks again
    calls = []
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(xla_cpu, "_named_in_jaxlib", lambda flag: True)
    monkeypatch.setattr(xla_cpu, "_probe", lambda flag: calls.append(flag) or (False, False))
    try:
        xla_cpu.flag_known.cache_clear()
        assert not flag_known(FUSION_FLAG)
        xla_cpu.flag_known.cache_clear()
        assert not flag_known(FUSION_FLAG) and len(calls) == 2
        assert not (tmp_path / "ditjax" / "xla_flags.json").exists()
    finally:
        xla_cpu.flag_known.cache_clear()
