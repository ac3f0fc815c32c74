"""Compile the fused decode kernel's Triton program on a machine without a GPU: compile time, registers, spills.

Pallas lowers the kernel to Triton IR on any machine (cross-platform lowering for "cuda"). This script takes the
IR that ``pallas_call(debug=True)`` prints and compiles it for sm_90 with a pip-installed Triton (not a project
dependency: ``pip install triton``; its bundled ptxas and cuobjdump do the rest). The Triton here is not the one
inside jaxlib, so the figures are a guide to the GPU compile, not a measurement of it.

    python -m benchmarks.triton_offline --preset hopper-medium --warps 4,8 --out triton_offline.json
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import io
import os
import re
import subprocess
import tempfile
import time

import jax
import jax.numpy as jnp

from benchmarks.common import device_info, write_json_atomic
from wsts_jax.configs import model_preset
from wsts_jax.model import fused_decode
from wsts_jax.model.gpt import init_params

_LOCATIONS = [r" \[unknown\]", r" loc\([^)]*\)", r' "[^"]*"\(#loc[0-9]*\)', r" #loc[0-9]*", r"\(#loc[0-9]*\)"]


def kernel_ttir(preset: str, dtype: str) -> str:
    """The Triton IR of the fused decode kernel for ``preset``'s model, as plain MLIR text."""
    cfg = dataclasses.replace(model_preset(preset), dtype=dtype)
    dt = jnp.dtype(dtype)
    T = cfg.transition_dim
    weights = fused_decode.stack_weights(init_params(cfg, jax.random.PRNGKey(0)), cfg.n_layer, dt)
    rows = fused_decode.ROWS
    cache = jnp.zeros((rows, cfg.n_layer, cfg.n_head, 5 * T, cfg.n_embd // cfg.n_head), dt)
    x, pos = jnp.zeros((rows, cfg.n_embd), dt), jnp.zeros((rows,), jnp.int32)

    def fn(x, p, k, v, w):
        return fused_decode.fused_rows(x, p, k, v, w, transition_dim=T, value_col=T - 1, interpret=False)

    printed = io.StringIO()
    original = fused_decode.pl.pallas_call
    fused_decode.pl.pallas_call = functools.partial(original, debug=True)
    try:
        with contextlib.redirect_stdout(printed):
            jax.jit(fn).trace(x, pos, cache, cache, weights).lower(lowering_platforms=("cuda",))
    finally:
        fused_decode.pl.pallas_call = original
    lines = printed.getvalue().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("module @"))
    end = next(i for i in range(start, len(lines)) if lines[i].startswith("}"))
    text = "\n".join(lines[start:end + 1])
    for pattern in _LOCATIONS:
        text = re.sub(pattern, "", text)
    return text


def compile_ttir(path: str, num_warps: int) -> dict:
    """Compile a ``.ttir`` file for sm_90 with pip's Triton; registers and stack from cuobjdump."""
    import triton
    from triton.backends.compiler import GPUTarget

    t0 = time.perf_counter()
    kernel = triton.compile(path, target=GPUTarget("cuda", 90, 32), options={"num_warps": num_warps,
                                                                              "num_stages": 1})
    result = {"num_warps": num_warps, "compile_s": time.perf_counter() - t0,
              "dynamic_shared_bytes": kernel.metadata.shared, "triton": triton.__version__}
    with tempfile.NamedTemporaryFile(suffix=".cubin") as cubin:
        cubin.write(kernel.asm["cubin"])
        cubin.flush()
        tool = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "cuobjdump")
        usage = subprocess.run([tool, "--dump-resource-usage", cubin.name], capture_output=True, text=True).stdout
    for key in ("REG", "STACK", "LOCAL"):
        found = re.search(rf"\b{key}:(\d+)", usage)
        result[key.lower()] = int(found.group(1)) if found else None
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="hopper-medium")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--warps", default="4,8")
    parser.add_argument("--slot-chunk", type=int, default=fused_decode.SLOT_CHUNK, help="cache slots per "
                        "online-softmax step (the module's SLOT_CHUNK, overridden for this compile)")
    parser.add_argument("--out", default="benchmarks/results/triton_offline.json")
    args = parser.parse_args()
    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")
    os.environ["TRITON_ALWAYS_COMPILE"] = "1"  # time the compile, not Triton's on-disk cache
    fused_decode.SLOT_CHUNK = args.slot_chunk
    text = kernel_ttir(args.preset, args.dtype)
    results = {"device": {**device_info(), "target": "sm_90, offline Triton compile (no GPU)"}, "preset": args.preset,
               "dtype": args.dtype, "slot_chunk": args.slot_chunk, "ttir_bytes": len(text), "cases": []}
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "kernel.ttir")
        with open(path, "w") as f:
            f.write(text)
        for warps in [int(w) for w in args.warps.split(",")]:
            case = compile_ttir(path, warps)
            results["cases"].append(case)
            write_json_atomic(args.out, results)
            print(case, flush=True)


if __name__ == "__main__":
    main()
