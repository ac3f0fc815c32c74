#!/usr/bin/env bash
# One device call: MPC env-steps/s (planning included) for 15, 1 and 64 seeds, both planners at 15, gym-physics
# hopper, TT's hopper planning config, fp32, random weights; one 100-step chunk per case (a rate, not a whole
# episode: every step of the rollout has the same fixed-shape cost). Compile timed apart. Results under $OUT.
set -u
source benchmarks/gpu_env.sh
M="python3 -m benchmarks.bench_mpc --preset hopper-medium --physics gym --steps 100 --chunk-steps 100"
timeout 100 $M --methods embs --batches 15 --deadline-s 90 --out $OUT/mpc_rate_embs15.json
timeout 100 $M --methods wsts --batches 15 --deadline-s 90 --out $OUT/mpc_rate_wsts15.json
timeout 110 $M --methods embs --batches 1 --deadline-s 100 --out $OUT/mpc_rate_embs1.json
timeout 200 $M --methods embs --batches 64 --deadline-s 190 --out $OUT/mpc_rate_embs64.json
