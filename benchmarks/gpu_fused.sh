#!/usr/bin/env bash
# One device call (fits the 10-minute limit): the fused Pallas decode (attention="fused") against the XLA decode on
# one card, hopper config, fp32. 0. the kernel alone: compile and run time against XLA's step (does it compile in
# time?); then, if it did: 1. agreement (logits, caches, plans) on the GPU; 2. planning latency, XLA vs fused, 1 and
# 15 contexts. If it did not: XLA's planner with and without command buffers (CUDA graphs around the scanned
# decode loop) instead. bf16 and a kernel-level profile: gpu_fused_more.sh. Results under $OUT.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --configs hopper --methods embs --naive-batches= --repeats 5"
timeout 150 python3 -m benchmarks.time_fused_step --rows 256,3840 --variants loop8,xla --out $OUT/fused_step.json
if grep -q '"loop8"' $OUT/fused_step.json 2>/dev/null; then
  timeout 100 python3 -m benchmarks.check_fused --configs hopper --dtypes float32 --out $OUT/check_fused.json
  timeout 130 $B --batches 1,15 --attention reduce --out $OUT/planning_reduce.json
  timeout 150 $B --batches 1,15 --attention fused --out $OUT/planning_fused.json
else
  echo "fused kernel did not compile in time: command buffers instead"
  timeout 130 $B --batches 1,15 --attention reduce --out $OUT/planning_reduce.json
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
  timeout 150 $B --batches 1,15 --attention reduce --tag cmdbuf --out $OUT/planning_reduce_cmdbuf.json
fi
