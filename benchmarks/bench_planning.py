"""Planning latency per MPC step: EM-BS and WSTS, KV-cached vs naive, 1 / 15 / 64 contexts vmapped.

Random weights at TT's D4RL model size (4 layers, 4 heads, width 128), TT's planning configs, a full
5-transition context. Compile time is reported apart from run time (median of ``--repeats`` after warm-up).

    python benchmarks/bench_planning.py --out benchmarks/results/planning.json
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp

from benchmarks.common import (
    add_cache_dtype_option,
    add_unroll_option,
    device_info,
    random_model,
    time_compiled,
    write_json_atomic,
)
from wsts_jax.configs import planner_preset
from wsts_jax.planning.decoder import default_attention, make_window, resolve_share_prefix
from wsts_jax.planning.planners import make_gpt_planner
from wsts_jax.types import TokenLayout

CONFIGS = {"hopper": "hopper-medium", "walker2d-medium": "walker2d-medium",
           "halfcheetah-medium": "halfcheetah-medium", **{f"{env}-medium-replay": f"{env}-medium-replay"
                                                          for env in ("hopper", "walker2d", "halfcheetah")}}


def contexts(layout: TokenLayout, batch: int, key: jax.Array):
    """``batch`` random full contexts (5 past transitions + current observation)."""
    k1, k2 = jax.random.split(key)
    past = jax.random.randint(k1, (batch, 5, layout.transition_dim), 0, layout.n_bins)
    obs = jax.random.randint(k2, (batch, layout.obs_dim), 0, layout.n_bins)
    n_past = jnp.full((batch,), 5, jnp.int32)
    return jax.vmap(lambda p, n, o: make_window(layout, 5, p, n, o))(past, n_past, obs)


def planner_inputs(layout: TokenLayout, batch: int):
    """What every planning benchmark feeds a :func:`batched` planner for ``batch`` contexts: random full
    contexts from ``PRNGKey(batch)`` and one key per context from ``PRNGKey(1)``. Returns (tokens
    ``[batch, C + 1]``, lengths ``[batch]``, keys ``[batch, 2]``)."""
    tokens, lengths = contexts(layout, batch, jax.random.PRNGKey(batch))
    return tokens, lengths, jax.random.split(jax.random.PRNGKey(1), batch)


def batched(plan):
    """A single-context ``plan(params, tokens, length, key)`` vmapped over contexts (params shared)."""
    return jax.vmap(plan, in_axes=(None, 0, 0, 0))


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--configs", default="hopper,walker2d-medium,halfcheetah-medium")
    parser.add_argument("--batches", default="1,15,64")
    parser.add_argument("--methods", default="embs,wsts")
    parser.add_argument("--naive-batches", default="1", help="batches for the full-recompute planner")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--share-prefix", type=lambda s: bool(int(s)), default=None,
                        help="1: candidates share their beam's KV cache, 0: a copy each (default: the backend's)")
    parser.add_argument("--attention", default=None, choices=("dot", "reduce"),
                        help="decode attention (default: the backend's)")
    add_cache_dtype_option(parser)
    add_unroll_option(parser)
    parser.add_argument("--covariance", default=None, choices=("diagonal", "qp", "tree"),
                        help="WSTS's covariance of the candidates' returns (default: the planner config's)")
    parser.add_argument("--risk", default=None, choices=("variance", "semivariance"),
                        help="WSTS's risk of a token (default: the planner config's)")
    parser.add_argument("--tag", default="", help="a label stored with every case (e.g. an XLA flag set)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--deadline-s", type=float, default=480.0, help="stop starting new cases after this")
    parser.add_argument("--out", default="benchmarks/results/planning.json")
    args = parser.parse_args()

    share = resolve_share_prefix(args.share_prefix, args.attention)
    start = time.time()
    results = {"device": device_info(), "cases": []}
    print(results["device"], flush=True)
    for name in args.configs.split(","):
        preset = CONFIGS[name]
        model_cfg, layout, params, centers = random_model(preset, args.dtype)
        for method in args.methods.split(","):
            plan_cfg = planner_preset(preset, method)
            if method == "wsts":  # the WSTS variants (issue 34); EM-BS has neither
                plan_cfg = dataclasses.replace(plan_cfg, **{k: v for k, v in (("covariance", args.covariance),
                                                                             ("risk", args.risk)) if v})
            for naive in (False, True):
                batches = args.naive_batches if naive else args.batches
                for batch in [int(b) for b in batches.split(",") if b]:
                    if time.time() - start > args.deadline_s:
                        print("deadline reached; stopping", flush=True)
                        write_json_atomic(args.out, results)
                        return
                    plan = make_gpt_planner(plan_cfg, model_cfg, centers, naive=naive,
                                            share_prefix=share, attention=None if naive else args.attention,
                                            unroll=args.unroll, cache_dtype=args.cache_dtype)
                    timing = time_compiled(batched(plan), params, *planner_inputs(layout, batch),
                                           repeats=args.repeats)
                    case = {"config": name, "method": method, "naive": naive, "batch": batch,
                            "horizon": plan_cfg.horizon, "beam_width": plan_cfg.beam_width,
                            "n_expand": plan_cfg.n_expand, "dtype": args.dtype,
                            "covariance": plan_cfg.covariance, "risk": plan_cfg.risk,
                            "cache_dtype": args.cache_dtype or args.dtype,
                            "share_prefix": share, "attention": args.attention or
                            default_attention(), "unroll": args.unroll, "tag": args.tag, **timing,
                            "per_context_s": timing["median_s"] / batch}
                    results["cases"].append(case)
                    write_json_atomic(args.out, results)
                    print(f"{name:20s} {method:5s} {'naive' if naive else 'cached':6s} {args.dtype} "
                          f"cache {args.cache_dtype or args.dtype} share "
                          f"{int(share)} {case['attention']} unroll {args.unroll} {args.tag} batch {batch:3d}: "
                          f"{timing['median_s'] * 1e3:9.1f} ms/plan-call  compile {timing['compile_s']:.1f} s",
                          flush=True)


if __name__ == "__main__":
    main()
