#!/usr/bin/env bash
# One device call: what the shorter re-encode (C+1-T slots, last block at one query) and the one-write-per-token
# decode bought, and the bf16 KV cache, hopper config (TT's: B 128, E 2, H 15, 5-transition context), random
# weights at TT's size. The baseline is the planner of 32b7d04, exported to .bench_base/ and carried
# (git archive 32b7d04 wsts_jax benchmarks | tar -x -C .bench_base); every case on the same card in the same
# call, most important first. Results: $OUT/encode_opt.json, one entry per case, merged after each.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --naive-batches= --repeats 5"
CASES_DIR=/tmp/eo CASES_OUT=$OUT/encode_opt${PART:-}.json CASE_DEFAULT_S=110
source benchmarks/gpu_cases.sh
part() { [ -z "${PART:-}" ] || [ "${PART}" = "$1" ]; }  # PART=a0 / a / b runs a part of the cases
if part a0 || part a; then
(cd .bench_base && PYTHONPATH=/tmp/site:$PWD run base $B --configs hopper --methods embs --batches 1,15)
run new $B --configs hopper --methods embs --batches 1,15
fi
if part a; then
run share $B --configs hopper --methods embs --batches 1,15 --share-prefix 1
run bf16cache $B --configs hopper --methods embs --batches 1,15 --cache-dtype bfloat16
fi
if part b; then
run wsts $B --configs hopper --methods wsts --batches 1,15
run others $B --configs walker2d-medium,halfcheetah-medium --methods embs --batches 15
run b64 $B --configs hopper --methods embs --batches 64
run b64bf16 $B --configs hopper --methods embs --batches 64 --cache-dtype bfloat16
fi
echo "done ($(( $(date +%s) - t0 )) s)"
