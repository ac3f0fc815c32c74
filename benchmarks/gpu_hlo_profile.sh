#!/usr/bin/env bash
# One device call: where the XLA planner's time goes, op by op. Command buffers are turned off so that every
# kernel carries its HLO op's name; the optimized HLO of each case is written beside the profile. Results under $OUT.
set -u
source benchmarks/gpu_env.sh
mkdir -p $OUT/hlo
XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 240 python3 -m benchmarks.profile_planning --configs hopper \
  --batches 1,15 --top 60 --tag _nocmdbuf --hlo-dir $OUT/hlo --out $OUT/profile_nocmdbuf.json
