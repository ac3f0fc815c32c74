#!/usr/bin/env bash
# One device call (about 9 minutes) for what the eleventh session's H200 runs left open, most wanted first:
# 1. physics: Gymnasium's hopper in MJX as `gym` against `gym-fast` (the solver capped at 8 + 8 iterations, 71%
#    fewer kernels per env step by the offline count), 15 envs: speed and agreement on the GPU;
# 2. the MPC rate with gym-fast physics at 15 and 1 seeds (predicted ~20-25 / 21 ms a step faster than gym's
#    203.0 / 66.3 ms), and at 15 with the model computing in bf16 (--plan-compute-dtype bfloat16; MPC_CASES);
# 3. the Pallas layers' one-step sweep (warps, rows per program, MLP chunk) beside XLA's decode step: why they
#    took 41.3 ms against XLA's 37.0 at one context with 2.6x fewer kernels;
# 4. the Pallas layers' agreement with XLA, now beside the XLA-against-XLA divergence under TF32-sized noise.
# Results: $OUT/next.json (one entry per case, merged after each), the MPC rates in $OUT/mpc_rate_*.json.
# Switches (1 = run, default 1): PHYSICS, MPC, STEP, CHECK.
set -u
source benchmarks/gpu_env.sh
CASES_DIR=/tmp/next CASES_OUT=$OUT/next.json CASE_DEFAULT_S=150
source benchmarks/gpu_cases.sh
[ "${PHYSICS:-1}" = 1 ] && CASE_S=120 run physics python3 -m benchmarks.bench_physics --env hopper --envs 15 --steps 100
[ "${MPC:-1}" = 1 ] && CASES="${MPC_CASES:-embs15F embs15HF embs1F}" bash benchmarks/gpu_mpc_rates.sh  # -> $OUT/mpc_rate_*.json
[ "${STEP:-1}" = 1 ] && CASE_S=90 run step python3 -m benchmarks.time_fused_step --rows 256,3840 \
  --variants ${STEP_VARIANTS:-xla,layers4,layers2,layers8,layers4c64,layers4r32,layers2c64}
[ "${CHECK:-1}" = 1 ] && run check python3 -m benchmarks.check_fused --configs hopper --dtypes float32 --batch 4 \
  --kernels layers --cache-dtypes none
echo "done ($(( $(date +%s) - t0 )) s)"
