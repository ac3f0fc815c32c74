#!/usr/bin/env bash
# One device call: a whole 1000-step MPC episode for 15 seeds of gym-physics hopper (Gymnasium's XML in MJX),
# TT's hopper planning config, random weights; compile and run timed apart, progress per 100-step chunk.
#   METHODS=embs,wsts DTYPE=float32 bash benchmarks/gpu_bench_mpc15.sh
set -u
source benchmarks/gpu_env.sh
timeout ${TOTAL_S:-560} python3 -m benchmarks.bench_mpc --preset hopper-medium --physics gym --batches 15 \
    --methods ${METHODS:-embs,wsts} --steps 1000 --chunk-steps 100 --deadline-s ${DEADLINE_S:-500} \
    --dtype ${DTYPE:-float32} --out $OUT/mpc15.json
