"""One decoded token through every block: the fused Pallas kernel against XLA's decode (compile and run apart).

TT's hopper model size, random weights, ``N`` streams with a full 5-transition cache each.

    python -m benchmarks.time_fused_step --rows 256,3840 --out fused_step.json
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp

from benchmarks.common import device_info, time_compiled, write_json_atomic
from wsts_jax.configs import model_preset
from wsts_jax.model import fused_decode
from wsts_jax.model.gpt import GPT, DecodeCache, init_params


def timed(fn, *args) -> dict[str, float]:
    timing = time_compiled(fn, *args, warmup=1, repeats=20)
    return {"compile_s": timing["compile_s"], "median_us": timing["median_s"] * 1e6}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="hopper-medium")
    parser.add_argument("--rows", default="256,3840")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--variants", default="xla,loop4,loop8", help="xla, or loopN: the fused kernel, N warps")
    parser.add_argument("--out", default="benchmarks/results/fused_step.json")
    args = parser.parse_args()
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
                warps = int(variant.removeprefix("loop"))

                def fn(x, p, k, v, w, warps=warps):
                    return fused_decode.fused_rows(x, p, k, v, w, transition_dim=T, value_col=T - 1,
                                                   num_warps=warps)

                case = timed(fn, x, pos, cache.k, cache.v, weights)
            case.update(rows=n, variant=variant)
            results["cases"].append(case)
            write_json_atomic(args.out, results)
            print(f"rows {n:5d} {variant:8s}: run {case['median_us']:9.1f} us  compile {case['compile_s']:.1f} s",
                  flush=True)


if __name__ == "__main__":
    main()
