#!/usr/bin/env bash
# One device call (about 6 minutes): a float32 model planned in bf16 (--plan-compute-dtype bfloat16, its
# LayerNorms now folded with the fold's matmul in float32) against float32, hopper config, EM-BS, random weights:
# 1. the planner alone at 1 and 15 contexts, both dtypes in one process each;
# 2. the MPC rate at 15 seeds with gym-fast physics, float32 and bf16 (gpu_mpc_rates.sh cases embs15F, embs15HF).
# Offline counts (H200 target): 13,390 / 12,167 kernels a call at 1 / 15 contexts in float32, 15,064 / 13,952 in bf16.
# Results: $OUT/bf16.json (the planner cases), $OUT/mpc_rate_*.json.
set -u
source benchmarks/gpu_env.sh
CASES_DIR=/tmp/bf16 CASES_OUT=$OUT/bf16.json CASE_DEFAULT_S=150
source benchmarks/gpu_cases.sh
B="python3 -m benchmarks.bench_planning --naive-batches= --repeats 5 --configs hopper --methods embs --batches ${BATCHES:-1,15}"
[ "${PLAN:-1}" = 1 ] && run fp32 $B --tag fp32
[ "${PLAN:-1}" = 1 ] && run bf16 $B --dtype bfloat16 --tag bf16compute
[ "${MPC:-1}" = 1 ] && CASES="${MPC_CASES:-embs15HF embs15F}" bash benchmarks/gpu_mpc_rates.sh
echo "done ($(( $(date +%s) - t0 )) s)"
