"""Does a bf16 KV cache change the plans? The same contexts and keys planned with a float32 and a bf16 cache.

Random weights at TT's size (the hardest case for agreement: near-flat logits put many tokens near a sampling
boundary), TT's hopper planning config. Reports, per method, the share of contexts whose executed plan and whose
first action tokens are identical, and the relative difference of the predicted return. As a yardstick, the same
for two float32 planners that differ only in rounding (the ``dot`` and ``reduce`` decode attention kernels).

    python -m benchmarks.cache_agreement --batch 64 --out benchmarks/results/cache_agreement.json
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from benchmarks.bench_planning import CONFIGS, contexts
from benchmarks.common import device_info, random_model, write_json_atomic
from wsts_jax.configs import planner_preset
from wsts_jax.planning.planners import make_gpt_planner
from wsts_jax.types import TokenLayout


def compare(layout: TokenLayout, method: str, name: str, ref, low) -> dict:
    """How alike two batches of plans (PlanInfo with a leading context axis) are."""
    same_plan = np.all(np.asarray(ref.plan) == np.asarray(low.plan), axis=(1, 2))
    act = layout.act_slice
    same_action = np.all(np.asarray(ref.plan)[:, 0, act] == np.asarray(low.plan)[:, 0, act], axis=1)
    rel = np.abs(np.asarray(low.predicted_return) - np.asarray(ref.predicted_return)) / np.maximum(
        np.abs(np.asarray(ref.predicted_return)), 1e-6)
    return {"method": method, "against_float32_reduce": name, "same_plan": float(same_plan.mean()),
            "same_first_action": float(same_action.mean()),
            "return_rel_diff_median": float(np.median(rel)), "return_rel_diff_max": float(rel.max())}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--config", default="hopper")
    parser.add_argument("--methods", default="embs,wsts")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--cache-dtype", default="bfloat16")
    parser.add_argument("--out", default="benchmarks/results/cache_agreement.json")
    args = parser.parse_args()

    preset = CONFIGS[args.config]
    model_cfg, layout, params, centers = random_model(preset)
    tokens, lengths = contexts(layout, args.batch, jax.random.PRNGKey(7))
    keys = jax.random.split(jax.random.PRNGKey(8), args.batch)
    results = {"device": device_info(), "config": args.config, "batch": args.batch, "cases": []}
    for method in args.methods.split(","):
        plan_cfg = planner_preset(preset, method)

        def run(plan_cfg=plan_cfg, **options):
            plan = make_gpt_planner(plan_cfg, model_cfg, centers, **options)
            return jax.jit(jax.vmap(plan, in_axes=(None, 0, 0, 0)))(params, tokens, lengths, keys)[1]

        ref = run(attention="reduce")
        for name, low in ((f"cache {args.cache_dtype}", run(attention="reduce", cache_dtype=args.cache_dtype)),
                          ("float32, dot attention", run(attention="dot"))):
            results["cases"].append(compare(layout, method, name, ref, low))
            write_json_atomic(args.out, results)
            print(results["cases"][-1], flush=True)


if __name__ == "__main__":
    main()
