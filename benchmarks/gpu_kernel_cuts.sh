#!/usr/bin/env bash
# One device call: what the sixth session's three kernel cuts bought (one QKV matmul per block and token, its
# weights concatenated once per plan; the token's own key selected into its slot inside the attention fusion; each
# LayerNorm folded into the matmul after it), which benchmarks/aot_kernels.py counts at -23% / -27% kernels per
# hopper call at 1 / 15 contexts. Hopper config, EM-BS, fp32, random weights, GPU defaults; the planner before them
# (6fb540d, exported to .bench_prev/ with `git archive 6fb540d wsts_jax benchmarks | tar -x -C .bench_prev`,
# carried) timed in the same call, then a kernel profile of the new planner (against the compile-only count).
# Results: $OUT/kernel_cuts.json, one entry per case, merged after each. PROFILE=0 skips the profile, CUBLAS=0
# the current planner with cuBLAS GEMMs, MEMORY=0 the bf16-cache and shared-prefix cases at 15 contexts.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --naive-batches= --repeats 5 --configs hopper --methods embs --batches ${BATCHES:-1,15}"
CASES_DIR=/tmp/kc CASES_OUT=$OUT/kernel_cuts.json CASE_DEFAULT_S=120
source benchmarks/gpu_cases.sh
(cd .bench_prev && PYTHONPATH=/tmp/site:$PWD run prev $B)
run new $B
# cuBLAS GEMMs instead of XLA's Triton ones: counted without a GPU at 48 instead of 53 kernels per obs token.
[ "${CUBLAS:-1}" = 1 ] && XLA_FLAGS=--xla_gpu_enable_triton_gemm=false run new_cublas $B --batches ${CUBLAS_BATCHES:-${BATCHES:-1,15}} --tag cublas
# At 15 contexts the time is memory: a bf16 KV cache (half the bytes each decoded token reads) and candidates
# sharing their beam's cache (no copy per candidate), each alone.
if [ "${MEMORY:-1}" = 1 ]; then
  run new_bf16cache $B --batches 15 --cache-dtype bfloat16 --tag bf16cache
  run new_share $B --batches 15 --share-prefix 1 --tag share
fi
[ "${PROFILE:-1}" = 1 ] && run profile python3 -m benchmarks.profile_planning --configs hopper --batches ${BATCHES:-1,15} --attention reduce --top 25
echo "done ($(( $(date +%s) - t0 )) s)"
