"""Start-up of ``wsts-jax evaluate`` as a user meets it: whole-process wall time of a tiny evaluation, cold (an
empty persistent compilation cache) and then warm (the same command again), on whatever device this runs.

The model is TT's halfcheetah size with random weights (start-up does not depend on the weights), saved as a
model folder; the command is ``wsts-jax evaluate --model DIR --preset halfcheetah-medium-replay --seeds 1
--max-steps 2`` in gym physics (issue 35's CPU target: cold <= 50 s, warm <= 20 s on the 2-core CPU).

    python -m benchmarks.bench_startup --out /tmp/bench/startup.json
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import device_info, random_discretizer, random_model, write_json_atomic


def save_random_model(preset: str, directory: str) -> str:
    """``preset``'s model with random weights and a random discretizer, saved where ``evaluate`` loads it."""
    from wsts_jax.model.checkpoint import TrainedModel

    rm = random_model(preset)
    model = TrainedModel(config=rm.config, params=rm.params, discretizer=random_discretizer(rm.layout),
                         metadata={"env_name": preset, "value_discount": 0.99, "note": "random weights (benchmark)"})
    model.save(directory)
    return directory


def timed_run(cmd: list[str], env: dict) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return wall, proc.stdout + proc.stderr


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="result JSON")
    parser.add_argument("--preset", default="halfcheetah-medium-replay")
    parser.add_argument("--physics", default="gym")
    parser.add_argument("--runs", type=int, default=2, help="the cold run, then warm runs")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = save_random_model(args.preset, os.path.join(tmp, "model"))
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": os.path.join(tmp, "jax_cache")}
        cmd = [sys.executable, "-m", "wsts_jax.cli", "evaluate", "--model", model_dir, "--preset", args.preset,
               "--physics", args.physics, "--seeds", "1", "--max-steps", "2", "--chunk-steps", "2",
               "--no-progress", "--force", "--out", os.path.join(tmp, "result.json")]
        walls = []
        for i in range(args.runs):
            wall, log = timed_run(cmd, env)
            walls.append(wall)
            print(f"{'cold' if i == 0 else 'warm'} run: {wall:.1f} s", flush=True)
        cache_files = sum(len(files) for _, _, files in os.walk(env["JAX_COMPILATION_CACHE_DIR"]))
    record = {"device": device_info(), "command": " ".join(cmd[1:]), "preset": args.preset, "physics": args.physics,
              "cold_s": walls[0], "warm_s": walls[1:], "warm_median_s": float(np.median(walls[1:])) if walls[1:]
              else None, "cache_entries": cache_files, "targets": {"cold_s": 50.0, "warm_s": 20.0}}
    write_json_atomic(args.out, record)
    print(record)


if __name__ == "__main__":
    main()
