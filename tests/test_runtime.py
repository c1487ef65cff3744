from ragnar_jax.runtime import cpu_flags


def test_cpu_flags_add_one_device_per_core_and_keep_the_users(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert cpu_flags(3) == "--xla_force_host_platform_device_count=3"
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    assert cpu_flags(2) == "--xla_dump_to=/tmp/x --xla_force_host_platform_device_count=2"
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    assert cpu_flags(8) == "--xla_force_host_platform_device_count=1"
