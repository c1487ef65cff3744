"""Process-wide JAX settings for entry points (the `ragnar` command, benchmarks).

The library never calls this on import: a program that embeds ragnar_jax keeps its own JAX
configuration. Entry points call `setup()` first.
"""

from __future__ import annotations

import os
from pathlib import Path


def setup(cache_dir: str | os.PathLike | None = None) -> None:
    """float64 for the model, and JAX's persistent compilation cache so a second run starts
    fast (default `~/.cache/ragnar-jax/jax`, or $RAGNAR_CACHE_DIR)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    default = Path.home() / ".cache" / "ragnar-jax" / "jax"
    cache = Path(cache_dir or os.environ.get("RAGNAR_CACHE_DIR", default))
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # a read-only home only costs compile time
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
