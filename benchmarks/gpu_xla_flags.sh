#!/usr/bin/env bash
# One device call: does letting XLA fuse more cut the kernels per decoded token (issue 3)? The current planner,
# hopper config, EM-BS, fp32, random weights, profiled (wall ms, kernels per call) under several XLA_FLAGS, one
# process per flag set (XLA reads its flags once). VARIANTS picks and orders them, BATCHES the contexts.
# Results: $OUT/xla_flags.json, one entry per variant, merged after each.
set -u
source benchmarks/gpu_env.sh
CASES_DIR=/tmp/xf CASES_OUT=$OUT/xla_flags.json CASE_DEFAULT_S=140
source benchmarks/gpu_cases.sh
P="python3 -m benchmarks.profile_planning --configs hopper --batches ${BATCHES:-1,15} --top 25"
flags() { case $1 in
  default) echo "" ;;
  tgemm) echo "--xla_gpu_triton_gemm_any=true" ;;
  cublaslt) echo "--xla_gpu_enable_cublaslt=true" ;;
  blocklevel) echo "--xla_gpu_experimental_enable_fusion_block_level_rewriter=true" ;;
  tgemm_block) echo "--xla_gpu_triton_gemm_any=true --xla_gpu_experimental_enable_fusion_block_level_rewriter=true" ;;
esac; }
for v in ${VARIANTS:-default tgemm blocklevel tgemm_block}; do
  run "$v" env XLA_FLAGS="$(flags "$v")" $P --tag "_$v"
done
echo "done ($(( $(date +%s) - t0 )) s)"
