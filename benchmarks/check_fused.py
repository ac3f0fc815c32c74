"""On the device: do the fused Pallas decodes (``attention="fused"`` / ``"fused_layers"``) agree with XLA's?

TT-size random weights. Reports the largest logit and cache differences of one decoded token for 256 streams,
and how often EM-BS plans with the two decoders pick the same first action (same key, same contexts).

Whole plans are chaotic: a rounding-sized change of the logits flips some of a plan's ~11,500 sampled tokens,
and the search then follows other beams. So each case also plans with XLA's decode over weights perturbed by
``--baseline-noise`` (relative, default 5e-4, about TF32's rounding) and reports the same two figures for that
pair (``baseline_*``): the divergence that rounding alone causes, to read the fused decode's against.

    python -m benchmarks.check_fused --out check_fused.json
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp

from benchmarks.bench_planning import CONFIGS, batched, contexts
from benchmarks.common import device_info, perturbed, write_json_atomic
from wsts_jax.configs import model_preset, planner_preset
from wsts_jax.model.gpt import GPT, init_params
from wsts_jax.planning.decoder import FUSED_KERNELS
from wsts_jax.planning.planners import make_gpt_planner
from wsts_jax.types import TokenLayout


def check_case(name: str, dtype: str, batch: int, kernel: str = "blocks", cache_dtype: str | None = None,
               baseline_noise: float = 5e-4) -> dict:
    """Agreement of the XLA decode and a fused one (``kernel``, as ``fused_decode.fused_blocks`` takes it) for
    one config, compute dtype and KV-cache dtype (``None``: the model's), beside the plans' divergence under
    ``baseline_noise`` (see the module docstring; 0 skips it)."""
    attention = next(option for option, k in FUSED_KERNELS.items() if k == kernel)  # the planner's name for it
    cfg = dataclasses.replace(model_preset(CONFIGS[name]), dtype=dtype)
    layout = TokenLayout(cfg.obs_dim, cfg.act_dim, cfg.n_bins)
    model = GPT(cfg)
    params = perturbed(init_params(cfg, jax.random.PRNGKey(0)), jax.random.PRNGKey(5))
    T, n = layout.transition_dim, 256
    window = 5 * T
    tokens = jax.random.randint(jax.random.PRNGKey(1), (n, window), 0, cfg.n_bins)
    _, cache = jax.jit(jax.vmap(lambda t: model.apply({"params": params}, t, method=GPT.forward)))(tokens)
    if cache_dtype is not None:
        cache = jax.tree_util.tree_map(lambda a: a.astype(jnp.dtype(cache_dtype)), cache)
    pos = jax.random.randint(jax.random.PRNGKey(2), (n,), T, window)
    # Not the token the cache was built from, so that a decode which fails to write its slot shows in the caches.
    tok = (tokens[jnp.arange(n), pos] + 1) % cfg.n_bins

    def step(method, *extra):
        one = lambda t, p, c: model.apply({"params": params}, t, p, c, *extra, method=method)  # noqa: E731
        return jax.jit(jax.vmap(one))(tok, pos, cache)

    ref_logits, ref_cache = step(GPT.decode, "reduce")
    fus_logits, fus_cache = step(GPT.decode_fused, None, kernel)
    f32 = lambda a: a.astype(jnp.float32)  # noqa: E731
    case = {"config": name, "dtype": dtype, "cache_dtype": cache_dtype or dtype, "attention": attention,
            "max_logit_err": float(jnp.max(jnp.abs(ref_logits - fus_logits))),
            "max_logit": float(jnp.max(jnp.abs(ref_logits))),
            "max_k_err": float(jnp.max(jnp.abs(f32(ref_cache.k) - f32(fus_cache.k)))),
            "max_v_err": float(jnp.max(jnp.abs(f32(ref_cache.v) - f32(fus_cache.v)))),
            "same_argmax": float(jnp.mean(jnp.argmax(ref_logits, -1) == jnp.argmax(fus_logits, -1)))}
    centers = jnp.tile(jnp.linspace(-1.0, 1.0, layout.n_bins), (T, 1))
    plan_cfg = planner_preset(CONFIGS[name], "embs")
    ctx, lengths = contexts(layout, batch, jax.random.PRNGKey(3))
    keys = jax.random.split(jax.random.PRNGKey(4), batch)
    runs = [("reduce", "reduce", params), (attention, attention, params)]
    if baseline_noise:
        runs.append(("baseline", "reduce", perturbed(params, jax.random.PRNGKey(9), baseline_noise, relative=True)))
    acts = {}
    for label, kind, weights in runs:
        plan = make_gpt_planner(plan_cfg, cfg, centers, share_prefix=False, attention=kind, cache_dtype=cache_dtype)
        action, info = jax.jit(batched(plan))(weights, ctx, lengths, keys)
        acts[label] = (action, info.predicted_return)
    case["max_predicted_return"] = float(jnp.max(jnp.abs(acts["reduce"][1])))
    for label, prefix in ((attention, ""), ("baseline", "baseline_")):
        if label in acts:
            case[f"{prefix}same_first_action"] = float(jnp.mean(jnp.all(acts["reduce"][0] == acts[label][0], -1)))
            case[f"{prefix}max_predicted_return_err"] = float(jnp.max(jnp.abs(acts["reduce"][1] - acts[label][1])))
    if baseline_noise:
        case["baseline_noise"] = baseline_noise
    return case


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--configs", default="hopper,walker2d-medium")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--batch", type=int, default=15)
    parser.add_argument("--kernels", default="blocks,layers", help="fused kernels to check (fused_blocks' kernel)")
    parser.add_argument("--cache-dtypes", default="none", help="e.g. none,bfloat16 (none: the model's dtype)")
    parser.add_argument("--baseline-noise", type=float, default=5e-4,
                        help="relative weight noise of the XLA-against-XLA plan baseline (0: none)")
    parser.add_argument("--out", default="benchmarks/results/check_fused.json")
    args = parser.parse_args()
    results = {"device": device_info(), "cases": []}
    print(results["device"], flush=True)
    for name in args.configs.split(","):
        for dtype in args.dtypes.split(","):
            for kernel in args.kernels.split(","):
                for cache_dtype in args.cache_dtypes.split(","):
                    case = check_case(name, dtype, args.batch, kernel, None if cache_dtype == "none" else cache_dtype,
                                      args.baseline_noise)
                    results["cases"].append(case)
                    write_json_atomic(args.out, results)
                    print(case, flush=True)

if __name__ == "__main__":
    main()
