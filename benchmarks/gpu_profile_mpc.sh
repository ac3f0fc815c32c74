#!/usr/bin/env bash
# One device call: a kernel-level profile of the hopper planner (1 and 15 contexts, fp32), then the 15-seed,
# 1000-step gym-physics hopper MPC episode with EM-BS (issue 4's figure).
set -u
source benchmarks/gpu_env.sh
timeout ${PROFILE_S:-200} python3 -m benchmarks.profile_planning --configs hopper --batches 1,15 \
    --out $OUT/profile_planning.json 2>&1 | tee $OUT/profile.log
METHODS=embs TOTAL_S=${MPC_S:-370} DEADLINE_S=340 bash benchmarks/gpu_bench_mpc15.sh 2>&1 | tee $OUT/mpc15.log
