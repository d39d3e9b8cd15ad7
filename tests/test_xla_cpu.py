"""XLA:CPU flags: each is added once, a user's own setting is kept, and a flag jaxlib does not know is left out."""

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


def test_a_flag_jaxlib_does_not_know_is_left_out():
    env = {}
    assert set_cpu_flags(env, lambda flag: False) == [EIGEN_FLAG] and env["XLA_FLAGS"] == f"{EIGEN_FLAG}=false"
    assert flag_known(EIGEN_FLAG) and not flag_known("--xla_cpu_no_such_flag_in_any_jaxlib")
