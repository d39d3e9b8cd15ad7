"""The XLA:CPU hang workaround: the flag is added once, a user's own setting of it is kept."""

from ditjax.xla_cpu import FLAG, disable_eigen_threads


def test_flag_added_to_empty_and_existing_flags():
    env = {}
    assert disable_eigen_threads(env) and env["XLA_FLAGS"] == f"{FLAG}=false"
    assert not disable_eigen_threads(env) and env["XLA_FLAGS"] == f"{FLAG}=false"   # idempotent
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    assert disable_eigen_threads(env) and env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {FLAG}=false"


def test_users_own_setting_wins():
    env = {"XLA_FLAGS": f"{FLAG}=true --xla_force_host_platform_device_count=2"}
    assert not disable_eigen_threads(env)
    assert env["XLA_FLAGS"] == f"{FLAG}=true --xla_force_host_platform_device_count=2"
