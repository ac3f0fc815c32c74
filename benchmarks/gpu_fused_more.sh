#!/usr/bin/env bash
# One device call after gpu_fused.sh: the fused planner with a bf16 model against XLA's bf16 planner, 4 vs 8 warps,
# and kernel-level profiles of both planners (hopper, 1 and 15 contexts). Results under $OUT.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --configs hopper --methods embs --naive-batches= --repeats 5"
timeout 120 $B --batches 1,15 --attention reduce --dtype bfloat16 --out $OUT/planning_reduce_bf16.json
timeout 120 $B --batches 1,15 --attention fused --dtype bfloat16 --out $OUT/planning_fused_bf16.json
timeout 90 python3 -m benchmarks.time_fused_step --rows 256,3840 --variants loop4,loop8 --out $OUT/fused_warps.json
timeout 120 python3 -m benchmarks.profile_planning --configs hopper --batches 1,15 --attention fused \
    --out $OUT/profile_fused.json 2>&1 | tee $OUT/profile_fused.log
timeout 100 python3 -m benchmarks.profile_planning --configs hopper --batches 1,15 --attention reduce \
    --out $OUT/profile_reduce.json 2>&1 | tee $OUT/profile_reduce.log
