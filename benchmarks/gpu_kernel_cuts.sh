#!/usr/bin/env bash
# One device call: what the sixth session's three kernel cuts bought (one QKV matmul per block and token, its
# weights concatenated once per plan; the token's own key selected into its slot inside the attention fusion; each
# LayerNorm folded into the matmul after it), which benchmarks/aot_kernels.py counts at -23% / -27% kernels per
# hopper call at 1 / 15 contexts, and the eighth session's two candidates beside them: the per-token loops fully
# unrolled (counted at -9% / -10% more) and the Pallas decode split into two kernels per block
# (attention="fused_layers"). Hopper config, EM-BS, fp32, random weights, GPU defaults; the planner before the
# cuts (6fb540d, exported to .bench_prev/ with `git archive 6fb540d wsts_jax benchmarks | tar -x -C .bench_prev`,
# carried) timed in the same call.
# Results: $OUT/kernel_cuts.json, one entry per case, merged after each, most wanted first. Switches (1 = run):
# STEP (one decode step alone, XLA against the Pallas kernels and a sweep of their settings), LAYERS,
# LAYERS_UNROLL, LAYERS_BF16 (the same over a bf16 cache), CHECK (the Pallas layers' agreement with XLA),
# UNROLL, PREV (default 1); CUBLAS (the current planner with cuBLAS GEMMs), MEMORY (the bf16 cache and the
# shared prefix at 15 contexts), PROFILE, PROFILE_LAYERS (default 0).
set -u
source benchmarks/gpu_env.sh
BATCHES=${BATCHES:-1,15}
B="python3 -m benchmarks.bench_planning --naive-batches= --repeats 5 --configs hopper --methods embs --batches $BATCHES"
CASES_DIR=/tmp/kc CASES_OUT=$OUT/kernel_cuts.json CASE_DEFAULT_S=120
source benchmarks/gpu_cases.sh
# First the decode step alone (seconds): XLA against the Pallas kernels, with a small tuning sweep of the new one.
[ "${STEP:-1}" = 1 ] && CASE_S=90 run step python3 -m benchmarks.time_fused_step --rows 128,256,1920,3840 \
  --variants ${STEP_VARIANTS:-xla,loop8,layers4,layers2,layers8,layers4c64,layers4r32,layers2c64}
run new $B
[ "${LAYERS:-1}" = 1 ] && CASE_S=150 run new_layers $B --attention fused_layers --tag layers
[ "${LAYERS_UNROLL:-1}" = 1 ] && CASE_S=200 run new_layers_unroll $B --attention fused_layers --unroll 0 --tag layers_unroll
# The same over a bf16 KV cache (half the bytes each token's attention reads: 15 contexts is bound by them).
[ "${LAYERS_BF16:-1}" = 1 ] && CASE_S=150 run new_layers_unroll_bf16cache $B --batches 15 --attention fused_layers \
  --unroll 0 --cache-dtype bfloat16 --tag layers_unroll_bf16cache
# The Pallas layers against XLA on this GPU (logits, caches, plans), before more timings.
[ "${CHECK:-1}" = 1 ] && run check python3 -m benchmarks.check_fused --configs hopper --dtypes float32 --batch 4 \
  --kernels ${CHECK_KERNELS:-layers} --cache-dtypes ${CHECK_CACHE:-none,bfloat16}
[ "${UNROLL:-1}" = 1 ] && CASE_S=200 run new_unroll $B --unroll 0 --tag unroll
[ "${PREV:-1}" = 1 ] && (cd .bench_prev && PYTHONPATH=/tmp/site:$PWD run prev $B)
# cuBLAS GEMMs instead of XLA's Triton ones: counted without a GPU at 48 instead of 53 kernels per obs token.
[ "${CUBLAS:-0}" = 1 ] && XLA_FLAGS=--xla_gpu_enable_triton_gemm=false run new_cublas $B --batches ${CUBLAS_BATCHES:-$BATCHES} --tag cublas
# At 15 contexts the time is memory: a bf16 KV cache (half the bytes each decoded token reads) and candidates
# sharing their beam's cache (no copy per candidate), each alone.
if [ "${MEMORY:-0}" = 1 ]; then
  run new_bf16cache $B --batches 15 --cache-dtype bfloat16 --tag bf16cache
  run new_share $B --batches 15 --share-prefix 1 --tag share
fi
[ "${PROFILE:-0}" = 1 ] && run profile python3 -m benchmarks.profile_planning --configs hopper --batches $BATCHES --attention reduce --top 25
# Where the time goes in the candidate for the 15-context target: the unrolled Pallas layers over a bf16 cache.
[ "${PROFILE_LAYERS:-0}" = 1 ] && run profile_layers python3 -m benchmarks.profile_planning --configs hopper \
  --batches ${PROFILE_BATCHES:-15} --attention fused_layers --unroll 0 --cache-dtype bfloat16 --top 25 --tag layers_unroll_bf16cache
echo "done ($(( $(date +%s) - t0 )) s)"
