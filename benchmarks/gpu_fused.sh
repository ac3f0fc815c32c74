#!/usr/bin/env bash
# One device call (fits the 10-minute limit): the fused Pallas decode (attention="fused") against the XLA decode on
# one card, hopper config. 0. the kernel alone: compile and run time against XLA's step (does it compile fast?);
# 1. agreement (logits, caches, plans) on the GPU; 2. planning latency, XLA vs fused, fp32, 1 and 15 contexts.
# bf16 and a kernel-level profile: gpu_fused_more.sh. Results under $OUT.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --configs hopper --methods embs --naive-batches= --repeats 5"
timeout 150 python3 -m benchmarks.time_fused_step --rows 256,3840 --variants loop8,xla --out $OUT/fused_step.json
timeout 100 python3 -m benchmarks.check_fused --configs hopper --dtypes float32 --out $OUT/check_fused.json
timeout 130 $B --batches 1,15 --attention reduce --out $OUT/planning_reduce.json
timeout 150 $B --batches 1,15 --attention fused --out $OUT/planning_fused.json
