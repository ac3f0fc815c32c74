"""Training throughput (tokens/s) at TT's hopper (T = 16) and walker2d (T = 25) shapes, batch 256.

Random token data of the right shape (throughput does not depend on the values); ``--steps`` optimizer steps
per compiled ``lax.scan`` call, compile time apart, median over ``--repeats`` calls.

    python -m benchmarks.bench_training --out benchmarks/results/training.json
"""

from __future__ import annotations

import argparse
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import device_info, time_compiled, write_json_atomic
from wsts_jax.configs import TrainConfig, model_preset
from wsts_jax.data.windows import TokenStore
from wsts_jax.model.gpt import GPT, init_params
from wsts_jax.training.core import column_weights, init_train_state, make_optimizer, train_steps


def random_store(transition_dim: int, n_bins: int, rows: int, seq: int) -> TokenStore:
    tokens = np.random.default_rng(0).integers(0, n_bins, size=(rows + seq, transition_dim)).astype(np.uint8)
    return TokenStore(tokens=jnp.asarray(tokens), starts=jnp.arange(rows, dtype=jnp.int32), seq_transitions=seq,
                      n_bins=n_bins)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--presets", default="hopper-medium,walker2d-medium")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="benchmarks/results/training.json")
    args = parser.parse_args()
    results = {"device": device_info(), "cases": []}
    print(results["device"], flush=True)
    for preset in args.presets.split(","):
        for dtype in args.dtypes.split(","):
            model_cfg = dataclasses.replace(model_preset(preset), dtype=dtype)
            train_cfg = TrainConfig()
            store = random_store(model_cfg.transition_dim, model_cfg.n_bins, 100_000, model_cfg.seq_transitions)
            tx = make_optimizer(train_cfg, store.n_windows)
            state = init_train_state(init_params(model_cfg, jax.random.PRNGKey(0)), tx, jax.random.PRNGKey(1))
            fn = functools.partial(train_steps, model=GPT(model_cfg), tx=tx,
                                   weights=column_weights(model_cfg, train_cfg), batch_size=train_cfg.batch_size,
                                   n_steps=args.steps)
            timing = time_compiled(fn, state, store, warmup=1, repeats=args.repeats)
            tokens = train_cfg.batch_size * model_cfg.block_size * args.steps
            case = {"preset": preset, "dtype": dtype, "transition_dim": model_cfg.transition_dim,
                    "block_size": model_cfg.block_size, "batch_size": train_cfg.batch_size,
                    "steps_per_call": args.steps, **timing, "tokens_per_s": tokens / timing["median_s"],
                    "steps_per_s": args.steps / timing["median_s"]}
            results["cases"].append(case)
            write_json_atomic(args.out, results)
            print(f"{preset:18s} T={model_cfg.transition_dim:2d} {dtype:9s}: {case['tokens_per_s']:.3g} tokens/s, "
                  f"{case['steps_per_s']:.1f} steps/s, compile {timing['compile_s']:.1f} s", flush=True)


if __name__ == "__main__":
    main()
