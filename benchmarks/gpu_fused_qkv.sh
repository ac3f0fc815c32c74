#!/usr/bin/env bash
# One device call: what one QKV matmul per block and token bought (the three projections' weights concatenated
# once per plan by the decoder's prepare, instead of by XLA inside the token loop). Hopper config, EM-BS, fp32,
# random weights, GPU defaults; the planner before the change (exported to .bench_prev/ with
# `git archive <commit> wsts_jax benchmarks | tar -x -C .bench_prev`, carried) in the same call.
# Results: $OUT/fused_qkv.json, one entry per case, merged after each.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --naive-batches= --repeats 5 --configs hopper --methods embs --batches ${BATCHES:-1,15}"
CASES_DIR=/tmp/fq CASES_OUT=$OUT/fused_qkv.json CASE_DEFAULT_S=120
source benchmarks/gpu_cases.sh
(cd .bench_prev && PYTHONPATH=/tmp/site:$PWD run prev $B)
run new $B
echo "done ($(( $(date +%s) - t0 )) s)"
