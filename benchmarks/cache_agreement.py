"""Does a bf16 KV cache, or bf16 compute, change the plans? The same contexts and keys planned with a float32
model and cache, with a bf16 cache, and with the float32 model computing in bf16 (``--compute-dtype``; its cache
in bf16 too).

Random weights at TT's size (the hardest case for agreement: near-flat logits put many tokens near a sampling
boundary) with random contexts, or a trained model (``--model DIR``, from ``wsts-jax train``) with contexts cut
from a dataset (``--dataset FILE``: the last real transitions and the next observation, as MPC builds them); TT's
planning config of ``--config``. Reports, per method, the share of contexts whose executed plan and whose
first action tokens are identical, and the relative difference of the predicted return. As a yardstick, the same
for two float32 planners that differ only in rounding (the ``dot`` and ``reduce`` decode attention kernels), and
the planner with the model's own weights against the default one with its fused QKV and folded LayerNorm weights
(``fold_weights=False``; the same function up to rounding).

    python -m benchmarks.cache_agreement --batch 64 --out benchmarks/results/cache_agreement.json
    python -m benchmarks.cache_agreement --model runs/hopper --dataset hopper-medium.hdf5 --out ...
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_planning import CONFIGS, batched, contexts
from benchmarks.common import device_info, random_model, write_json_atomic
from wsts_jax.configs import DataConfig, planner_preset
from wsts_jax.data import load_dataset
from wsts_jax.data.episodes import episodes_from_config
from wsts_jax.evaluation.rollout import transition_tokens
from wsts_jax.model.checkpoint import load_model
from wsts_jax.planning.decoder import make_window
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


def dataset_contexts(model, path: str, batch: int, context_transitions: int, seed: int = 0):
    """``batch`` planning windows from random steps of a dataset's episodes, as MPC builds them: the last
    ``context_transitions`` real transitions before the step (obs, action, reward, TT's value placeholder) and
    the step's observation, tokenized with the model's discretizer and cropped by TT's rule (which keeps
    ``context_transitions - 1`` of them whole). Returns (tokens ``[batch, C + 1]``, lengths ``[batch]``)."""
    layout, n_past = model.layout, context_transitions
    episodes = episodes_from_config(load_dataset(path), DataConfig())
    if (episodes.obs_dim, episodes.act_dim) != (layout.obs_dim, layout.act_dim):
        raise ValueError(f"{path}: obs/act sizes {episodes.obs_dim}/{episodes.act_dim}, but the model expects "
                         f"{layout.obs_dim}/{layout.act_dim}")
    long_enough = np.flatnonzero(episodes.lengths > n_past)
    if long_enough.size == 0:
        raise ValueError(f"{path}: no episode longer than {n_past} steps to cut a context from")
    rng = np.random.default_rng(seed)
    eps = rng.choice(long_enough, batch)
    steps = rng.integers(n_past, episodes.lengths[eps])
    rows = episodes.rows[(episodes.starts[eps] + steps)[:, None] + np.arange(-n_past, 1)[None]]  # [b, n_past+1, T]
    o, a = layout.obs_dim, layout.obs_dim + layout.act_dim
    rows = jnp.asarray(rows)
    tok = jax.vmap(jax.vmap(lambda r: transition_tokens(layout, model.discretizer, r[:o], r[o:a], r[a])))
    past = tok(rows[:, :-1])
    obs = model.discretizer.encode(rows[:, -1, :o])
    n = jnp.full((batch,), n_past, jnp.int32)
    return jax.vmap(lambda p, k, x: make_window(layout, context_transitions, p, k, x))(past, n, obs)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--config", default="hopper")
    parser.add_argument("--methods", default="embs,wsts")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--cache-dtype", default="bfloat16")
    parser.add_argument("--compute-dtype", default="bfloat16",
                        help="also plan with the model computing in this dtype (the cache in it too)")
    parser.add_argument("--model", help="trained model directory (default: random weights at TT's size)")
    parser.add_argument("--dataset", help="with --model: the dataset to cut contexts from (hdf5 / Minari)")
    parser.add_argument("--out", default="benchmarks/results/cache_agreement.json")
    args = parser.parse_args()

    preset = CONFIGS[args.config]
    if args.model:
        if not args.dataset:
            parser.error("--model needs --dataset (the contexts are cut from it)")
        model = load_model(args.model)
        model_cfg, layout, params, temperature = model.config, model.layout, model.params, model.temperature
        centers = jnp.asarray(model.discretizer.centers)
        tokens, lengths = dataset_contexts(model, args.dataset, args.batch,
                                           planner_preset(preset, "embs").context_transitions)
    else:
        model_cfg, layout, params, centers = random_model(preset)
        temperature = 1.0
        tokens, lengths = contexts(layout, args.batch, jax.random.PRNGKey(7))
    keys = jax.random.split(jax.random.PRNGKey(8), args.batch)
    results = {"device": device_info(), "config": args.config, "batch": args.batch,
               "model": args.model or "random weights", "dataset": args.dataset, "cases": []}
    for method in args.methods.split(","):
        plan_cfg = planner_preset(preset, method)

        def run(plan_cfg=plan_cfg, **options):
            plan = make_gpt_planner(plan_cfg, model_cfg, centers, temperature, **options)
            return jax.jit(batched(plan))(params, tokens, lengths, keys)[1]

        ref = run(attention="reduce")
        for name, low in ((f"cache {args.cache_dtype}", run(attention="reduce", cache_dtype=args.cache_dtype)),
                          (f"compute {args.compute_dtype}, cache alike",
                           run(attention="reduce", compute_dtype=args.compute_dtype)),
                          ("float32, dot attention", run(attention="dot")),
                          ("float32, unfolded weights", run(attention="reduce", fold_weights=False))):
            results["cases"].append(compare(layout, method, name, ref, low))
            write_json_atomic(args.out, results)
            print(results["cases"][-1], flush=True)


if __name__ == "__main__":
    main()
