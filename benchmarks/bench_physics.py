"""Env-steps per second of the MJX tasks per physics variant (random actions, ``--envs`` vmapped, one
``lax.scan`` of ``--steps`` steps), and how far ``gym-fast`` drifts from ``gym`` under the same actions.

    python -m benchmarks.bench_physics --env hopper --out benchmarks/results/physics_hopper.json
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks.common import device_info, write_json_atomic
from wsts_jax.envs import make_env


def rollout_fn(env, steps: int):
    """``(keys [n], actions [steps, n, act_dim]) -> qpos [steps, n, nq]`` under jit."""

    def one(key, actions):
        def body(state, action):
            state = env.step(state, action)
            return state, state.brax_state.pipeline_state.qpos

        return jax.lax.scan(body, env.reset(key), actions)[1]

    return jax.jit(jax.vmap(one, in_axes=(0, 1), out_axes=1))


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--physics", default="gym,gym-fast")
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out", default="benchmarks/results/physics.json")
    args = parser.parse_args()
    results = {"device": device_info(), "args": vars(args), "cases": []}
    print(results["device"], flush=True)
    keys = jax.random.split(jax.random.PRNGKey(0), args.envs)
    qpos = {}
    for physics in args.physics.split(","):
        env = make_env(args.env, physics)
        actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps, args.envs, env.act_dim),
                                     minval=env.action_low, maxval=env.action_high)
        run = rollout_fn(env, args.steps)
        t0 = time.perf_counter()
        compiled = run.lower(keys, actions).compile()
        compile_s = time.perf_counter() - t0
        compiled(keys, actions).block_until_ready()
        t0 = time.perf_counter()
        qpos[physics] = np.asarray(compiled(keys, actions).block_until_ready())
        run_s = time.perf_counter() - t0
        case = {"env": args.env, "physics": physics, "n_envs": args.envs, "steps": args.steps,
                "compile_s": compile_s, "run_s": run_s, "env_steps_per_s": args.envs * args.steps / run_s}
        if "gym" in qpos and physics != "gym":
            finite = np.isfinite(qpos[physics]) & np.isfinite(qpos["gym"])
            case["max_abs_qpos_diff_vs_gym"] = float(np.max(np.abs(qpos[physics] - qpos["gym"])[finite]))
        results["cases"].append(case)
        write_json_atomic(args.out, results)
        print({k: (round(v, 6) if isinstance(v, float) else v) for k, v in case.items()}, flush=True)


if __name__ == "__main__":
    main()
