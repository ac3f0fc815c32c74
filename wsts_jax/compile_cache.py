"""JAX's persistent compilation cache, on by default for the command line.

A process whose shapes were compiled before (the same planner, env and batch) then loads its XLA programs from
disk instead of compiling them again: the planner's and the rollout's compiles are most of a short run's time.
"""

from __future__ import annotations

import os

import jax

#: Environment variable JAX itself reads for the cache folder; when set it wins over the default below.
ENV_VAR = "JAX_COMPILATION_CACHE_DIR"


def default_cache_dir() -> str:
    """``$XDG_CACHE_HOME/wsts-jax/jax`` (``~/.cache/wsts-jax/jax`` when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "wsts-jax", "jax")


def enable_compile_cache(directory: str | None = None) -> str:
    """Turn JAX's persistent compilation cache on in ``directory`` (default: ``$JAX_COMPILATION_CACHE_DIR``, else
    :func:`default_cache_dir`) and return the folder.

    Every program is stored, however fast it compiled (JAX's own threshold is one second): building an MJX env
    compiles ~50 tiny copies of its model's arrays (Brax's ``mjcf.load_model``), each 50-100 ms on a 2-core CPU,
    several seconds of every start that the cache then saves."""
    directory = directory or os.environ.get(ENV_VAR) or default_cache_dir()
    os.makedirs(directory, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return directory
