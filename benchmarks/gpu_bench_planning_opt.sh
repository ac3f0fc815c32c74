#!/usr/bin/env bash
# One device call: what each planner choice buys, hopper config (TT's: B 128, E 2, H 15, 5-transition context),
# random weights at TT's size. The baseline is the previous commit's planner (afe9600), exported to
# .bench_base/ and carried (git archive afe9600 wsts_jax benchmarks | tar -x -C .bench_base); every case on the
# same card in the same call, most important first. Results: $OUT/planning_opt.json, one entry per case, merged after each.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --naive-batches= --repeats 5"
CASES_DIR=/tmp/po CASES_OUT=$OUT/planning_opt.json CASE_DEFAULT_S=120
source benchmarks/gpu_cases.sh
(cd .bench_base && PYTHONPATH=/tmp/site:$PWD run base $B --configs hopper --methods embs --batches 1,15)
run new $B --configs hopper --methods embs --batches 1,15
run bf16 $B --configs hopper --methods embs --batches 1,15 --dtype bfloat16
run wsts $B --configs hopper --methods wsts --batches 15
run noshare $B --configs hopper --methods embs --batches 15 --share-prefix 0
run others $B --configs walker2d-medium,halfcheetah-medium --methods embs --batches 15 --dtype bfloat16
run dot $B --configs hopper --methods embs --batches 15 --attention dot
XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
  run cmdbuf $B --configs hopper --methods embs --batches 1 --tag cmdbuf
run b64 $B --configs hopper --methods embs --batches 64 --dtype bfloat16
echo "done ($(( $(date +%s) - t0 )) s)"
