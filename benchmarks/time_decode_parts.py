"""The planner's three model calls, timed alone at its shapes: one window re-encode of ``B`` beams, one decoded
token for ``B`` beams, one branch-decoded token for ``B`` candidates over their beams' caches.

TT's hopper model size (random weights), ``B = 128`` (TT's beam width), the preset's full window. Medians of
``--repeats`` calls of each jitted function after one warm-up; compile not included.

    python -m benchmarks.time_decode_parts --attention dot --out benchmarks/results/decode_parts.json
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from benchmarks.common import device_info, random_model, time_runs, write_json_atomic
from wsts_jax.configs import planner_preset
from wsts_jax.planning.decoder import gpt_decoder


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="hopper-medium")
    parser.add_argument("--attention", default="dot", choices=("dot", "reduce"))
    parser.add_argument("--beams", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default="benchmarks/results/decode_parts.json")
    args = parser.parse_args()

    cfg, layout, params, _ = random_model(args.preset)
    T = layout.transition_dim
    context = planner_preset(args.preset, "embs").context_transitions
    slots = layout.max_window(context) + 1  # the planner's window: C + 1 slots, at most C + 1 - T filled after the crop
    decoder = gpt_decoder(cfg, branch_slots=cfg.act_dim + 1, attention=args.attention)
    tokens = jax.random.randint(jax.random.PRNGKey(1), (args.beams, slots), 0, cfg.n_bins)
    length = jnp.int32(slots - T)
    if hasattr(decoder, "encode_within"):  # absent in older checkouts (the baseline)
        encode = jax.jit(jax.vmap(lambda t: decoder.encode_within(params, t, length, slots - T)))
    else:
        encode = jax.jit(jax.vmap(lambda t: decoder.encode(params, t, length)))
    _, cache = encode(tokens)
    position = length + cfg.obs_dim - 1
    decode = jax.jit(jax.vmap(lambda tok, c: decoder.decode(params, tok, position, c)))
    branch = jax.vmap(lambda c: decoder.branch(c, position))(cache)
    decode_branch = jax.jit(jax.vmap(lambda tok, c, b: decoder.decode_branch(params, tok, position, c, b)))
    runs = {"encode": (encode, tokens), "decode": (decode, tokens[:, 0], cache),
            "decode_branch": (decode_branch, tokens[:, 0], cache, branch)}
    results = {"device": device_info(), "preset": args.preset, "attention": args.attention, "beams": args.beams,
               "ms": {}}
    for name, (fn, *inputs) in runs.items():
        results["ms"][name] = time_runs(fn, *inputs, warmup=1, repeats=args.repeats)["median_s"] * 1e3
        print(f"{name:14s} {results['ms'][name]:8.2f} ms", flush=True)
    write_json_atomic(args.out, results)


if __name__ == "__main__":
    main()
