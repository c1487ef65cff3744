"""Process-wide JAX settings for entry points (the `ragnar` command, benchmarks).

The library never calls this on import: a program that embeds ragnar_jax keeps its own JAX
configuration. Entry points call `setup()` first.
"""

from __future__ import annotations

import os
from pathlib import Path


def cpu_flags(devices: int | None = None) -> str:
    """XLA_FLAGS for the CPU backend: one host device per core, which `sweep` and `tune`
    shard their batches over. Flags already in $XLA_FLAGS win.

    No vector-width flag: with jax 0.10.2 `--xla_cpu_prefer_vector_width=512` miscompiles the
    batched controller (every run loses its FK estimate at t = 0).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return flags
    return f"{flags} --xla_force_host_platform_device_count={devices or os.cpu_count() or 1}".strip()


def setup(cache_dir: str | os.PathLike | None = None, cpu_devices: int | None = None,
          sync_dispatch: bool = False) -> None:
    """float64 for the model, the CPU flags of `cpu_flags` (cpu_devices host devices, default
    one per core), and JAX's persistent compilation cache so a second run starts fast
    (default `~/.cache/ragnar-jax/jax`, or $RAGNAR_CACHE_DIR). sync_dispatch: small CPU
    computations run on the calling thread (a control loop's latency). Call before JAX starts
    its backend (the first array made)."""
    os.environ["XLA_FLAGS"] = cpu_flags(cpu_devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    if sync_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    use_compilation_cache(cache_dir)


def use_compilation_cache(cache_dir: str | os.PathLike | None = None) -> None:
    """JAX's persistent compilation cache in `cache_dir` (default `~/.cache/ragnar-jax/jax`, or
    $RAGNAR_CACHE_DIR): a program compiled once loads from disk in later processes."""
    import jax

    default = Path.home() / ".cache" / "ragnar-jax" / "jax"
    cache = Path(cache_dir or os.environ.get("RAGNAR_CACHE_DIR", default))
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # a read-only home only costs compile time
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
