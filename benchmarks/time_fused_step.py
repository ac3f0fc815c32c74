"""One decoded token through every block: the fused Pallas kernels against XLA's decode (compile and run apart).

TT's hopper model size, random weights, ``N`` streams with a full 5-transition cache each. Variants: ``xla``;
``loopW``: :func:`~wsts_jax.model.fused_decode.fused_rows` (one kernel for all blocks) with ``W`` warps;
``layersW``: :func:`~wsts_jax.model.fused_decode.layered_rows` (two kernels per block) with ``W`` warps. Either
takes ``rR`` (``R`` streams per program instead of ``ROWS``) and ``cC`` (``C`` hidden units per MLP chunk
instead of ``MLP_CHUNK``), e.g. ``layers2r32c64``: the tuning sweep for a GPU.

    python -m benchmarks.time_fused_step --rows 256,3840 --variants xla,layers4,layers8,layers4c64 --out fused_step.json
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import re

import jax
import jax.numpy as jnp

from benchmarks.common import device_info, time_compiled, write_json_atomic
from wsts_jax.configs import model_preset
from wsts_jax.model import fused_decode
from wsts_jax.model.gpt import GPT, DecodeCache, init_params


def timed(fn, *args) -> dict[str, float]:
    timing = time_compiled(fn, *args, warmup=1, repeats=20)
    return {"compile_s": timing["compile_s"], "median_us": timing["median_s"] * 1e6}


VARIANT = re.compile(r"^(loop|layers)(\d+)(?:r(\d+))?(?:c(\d+))?$")


def kernel_variant(name: str):
    """``(fused_decode's rows function, warps, rows per program, MLP chunk)`` of a variant name."""
    m = VARIANT.match(name)
    if m is None:
        raise ValueError(f"unknown variant {name!r}: expected xla, loopW or layersW, optionally with rR and cC")
    rows_fn = fused_decode.fused_rows if m.group(1) == "loop" else fused_decode.layered_rows
    rows = int(m.group(3) or fused_decode.ROWS)
    chunk = int(m.group(4) or fused_decode.MLP_CHUNK)
    return rows_fn, int(m.group(2)), rows, chunk


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="hopper-medium")
    parser.add_argument("--rows", default="256,3840")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--variants", default="xla,loop4,loop8", help="xla, or loopN: the fused kernel, N warps")
    parser.add_argument("--out", default="benchmarks/results/fused_step.json")
    args = parser.parse_args()
    for variant in args.variants.split(","):  # every name checked before anything runs
        if variant != "xla":
            kernel_variant(variant)
    cfg = dataclasses.replace(model_preset(args.preset), dtype=args.dtype)
    T = cfg.transition_dim
    model = GPT(cfg)
    params = init_params(cfg, jax.random.PRNGKey(0))
    dt = jnp.dtype(cfg.dtype)
    results = {"device": device_info(), "preset": args.preset, "dtype": args.dtype, "cases": []}
    print(results["device"], flush=True)
    for n in [int(r) for r in args.rows.split(",")]:
        shape = (n, cfg.n_layer, cfg.n_head, 5 * T, cfg.n_embd // cfg.n_head)
        cache = DecodeCache(k=jax.random.normal(jax.random.PRNGKey(1), shape).astype(dt),
                            v=jax.random.normal(jax.random.PRNGKey(2), shape).astype(dt))
        tok = jnp.zeros((n,), jnp.int32)
        pos = jnp.full((n,), 5 * T - 2, jnp.int32)
        for variant in args.variants.split(","):
            if variant == "xla":
                fn = jax.vmap(lambda t, p, c: model.apply({"params": params}, t, p, c, "reduce", method=GPT.decode))
                case = timed(fn, tok, pos, cache)
            else:
                weights = fused_decode.stack_weights(params, cfg.n_layer, dt)
                x = jnp.zeros((n, cfg.n_embd), dt)
                rows_fn, warps, rows, chunk = kernel_variant(variant)

                fn = functools.partial(rows_fn, transition_dim=T, value_col=T - 1, num_warps=warps, rows=rows,
                                       mlp_chunk=chunk)
                try:
                    case = timed(fn, x, pos, cache.k, cache.v, weights)
                except Exception as e:  # a configuration Triton cannot build (shared memory, registers): record it
                    case = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            case.update(rows=n, variant=variant)
            results["cases"].append(case)
            write_json_atomic(args.out, results)
            if "error" in case:
                print(f"rows {n:5d} {variant:12s}: {case['error']}", flush=True)
                continue
            print(f"rows {n:5d} {variant:12s}: run {case['median_us']:9.1f} us  compile {case['compile_s']:.1f} s",
                  flush=True)


if __name__ == "__main__":
    main()
