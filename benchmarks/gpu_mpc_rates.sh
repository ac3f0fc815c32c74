#!/usr/bin/env bash
# One device call: MPC env-steps/s (planning included) for 15, 1 and 64 seeds, both planners at 15, gym-physics
# hopper, TT's hopper planning config, fp32, random weights; one 100-step chunk per case (a rate, not a whole
# episode: every step of the rollout has the same fixed-shape cost). Compile timed apart. Results under $OUT.
# CASES picks and orders the cases (default: embs15 wsts15 embs1 embs64), e.g. CASES="wsts15 embs1"; a "bf"
# suffix stores the KV cache in bf16 (embs15bf), an "L" suffix plans with the Pallas layers and unrolled token
# loops (embs15L: --attention fused_layers --unroll 0), "Lbf" both (embs15Lbf).
set -u
source benchmarks/gpu_env.sh
M="python3 -m benchmarks.bench_mpc --preset hopper-medium --physics gym --steps 100 --chunk-steps 100"
for case in ${CASES:-embs15 wsts15 embs1 embs64}; do
  method=${case%%[0-9]*}; rest=${case#$method}; seeds=${rest%%[a-zA-Z]*}; extra=()
  [ "${rest#$seeds}" = bf ] && extra=(--cache-dtype bfloat16)
  [ "${rest#$seeds}" = L ] && extra=(--attention fused_layers --unroll 0)
  [ "${rest#$seeds}" = Lbf ] && extra=(--attention fused_layers --unroll 0 --cache-dtype bfloat16)
  box=$(( seeds >= 64 ? 190 : 95 ))
  echo "== $case ($(date +%T))"
  timeout $(( box + 10 )) $M --methods $method --batches $seeds --deadline-s $box "${extra[@]}" --out $OUT/mpc_rate_$case.json
done
