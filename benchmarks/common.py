"""Shared benchmark helpers: device description, compile/run timing, atomic JSON results."""

from __future__ import annotations

import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from typing import Any

import jax

from wsts_jax.io import write_json_atomic  # noqa: F401  (re-exported for the scripts)


def device_info() -> dict[str, Any]:
    """The device kind as JAX names it, the GPU name from nvidia-smi when present, and versions."""
    info = {
        "device_kind": jax.devices()[0].device_kind,
        "platform": jax.devices()[0].platform,
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=20)
        if out.returncode == 0:
            info["nvidia_smi"] = out.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return info


def block(tree):
    return jax.tree_util.tree_map(lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x, tree)


def compile_timed(fn: Callable, *args) -> tuple[Callable, float]:
    """Compile ``jax.jit(fn)`` for ``args`` ahead of time. Returns (the compiled function, seconds it took)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def time_runs(compiled: Callable, *args, warmup: int = 3, repeats: int = 10) -> dict[str, float]:
    """Wall time of ``repeats`` runs of an already compiled function after ``warmup`` (seconds)."""
    for _ in range(warmup):
        block(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(compiled(*args))
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": repeats}


def time_compiled(fn: Callable, *args, warmup: int = 3, repeats: int = 10) -> dict[str, float]:
    """Compile ``jax.jit(fn)`` ahead of time (timed apart), then time ``repeats`` runs after ``warmup``."""
    compiled, compile_s = compile_timed(fn, *args)
    return {"compile_s": compile_s, **time_runs(compiled, *args, warmup=warmup, repeats=repeats)}
