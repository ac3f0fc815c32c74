#!/usr/bin/env bash
# One device call (about 3 minutes; BF16=0, about 2): XLA's split-K GEMMs against none, hopper config, EM-BS, random
# weights, the planner at one context, each case in one process, the default beside it in the same call.
# At one context XLA splits the decode's small-M matmuls (K = 128 to 512) into 4 to 16 partial products summed
# by the next kernel, which keeps the residual add and the LayerNorm statistics in kernels of their own.
# --xla_gpu_experimental_force_split_k=1 turns that off: offline (H200 target) 13,390 -> 11,671 kernels a call
# (55.8 -> 48.6 a token). At 15 contexts XLA does not split them anyway (12,167 -> 12,166 kernels), so only one
# context is timed here (15 contexts in both dtypes: gpu_bf16.sh). Whether the unsplit GEMMs' fewer programs cost
# more than the launches saved is what this measures, in float32 and, unless BF16=0, for a model in bf16 (which
# plans exactly as --plan-compute-dtype bfloat16 does). Results: $OUT/splitk.json (one entry per case).
set -u
source benchmarks/gpu_env.sh
CASES_DIR=/tmp/splitk CASES_OUT=$OUT/splitk.json CASE_DEFAULT_S=120
source benchmarks/gpu_cases.sh
B="python3 -m benchmarks.bench_planning --naive-batches= --repeats 5 --configs hopper --methods embs --batches 1"
SK=--xla_gpu_experimental_force_split_k=1
run fp32 $B --tag fp32
XLA_FLAGS=$SK run fp32_sk1 $B --tag fp32_sk1
[ "${BF16:-1}" = 1 ] && run bf16 $B --dtype bfloat16 --tag bf16compute
[ "${BF16:-1}" = 1 ] && XLA_FLAGS=$SK run bf16_sk1 $B --dtype bfloat16 --tag bf16compute_sk1
echo "done ($(( $(date +%s) - t0 )) s)"
