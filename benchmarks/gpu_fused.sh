#!/usr/bin/env bash
# One device call: the fused Pallas decode (attention="fused") against the XLA decode on one card, hopper config.
# 0. the kernel alone: compile time and run time against XLA's step (the first question: does it compile fast?);
# 1. agreement (logits, caches, plans) on the GPU; 2. planning latency, XLA vs fused, fp32 and bf16, 1 and 15
# contexts; 3. a kernel-level profile of the fused planner. Results under $OUT.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --configs hopper --methods embs --naive-batches= --repeats 5"
timeout 200 python3 -m benchmarks.time_fused_step --rows 16,256,3840 --variants loop8,xla,loop4 \
    --out $OUT/fused_step.json
timeout 150 python3 -m benchmarks.check_fused --configs hopper --dtypes float32 --out $OUT/check_fused.json
timeout 130 $B --batches 1,15 --attention reduce --out $OUT/planning_reduce.json
timeout 150 $B --batches 1,15 --attention fused --out $OUT/planning_fused.json
timeout 120 $B --batches 1,15 --attention fused --dtype bfloat16 --out $OUT/planning_fused_bf16.json
timeout 100 python3 -m benchmarks.profile_planning --configs hopper --batches 1,15 --attention fused \
    --out $OUT/profile_fused.json 2>&1 | tee $OUT/profile_fused.log
