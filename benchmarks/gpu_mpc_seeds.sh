#!/usr/bin/env bash
# One device call: MPC env-steps/s for 1 and 64 seeds (issue 4; 15 seeds: gpu_fused_mpc.sh), gym-physics hopper,
# TT's hopper planning config, EM-BS, fp32, XLA decode, random weights. 1 seed: two 100-step chunks; 64 seeds: one
# (at ~1 s per step). Each case compiles for about a minute; the boxes leave room for it. Results under $OUT.
set -u
source benchmarks/gpu_env.sh
M="python3 -m benchmarks.bench_mpc --preset hopper-medium --physics gym --methods embs --chunk-steps 100 --attention reduce"
timeout 170 $M --batches 1 --steps 200 --deadline-s 160 --out $OUT/mpc1.json
timeout 400 $M --batches 64 --steps 100 --deadline-s 390 --out $OUT/mpc64.json
