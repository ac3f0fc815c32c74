#!/usr/bin/env bash
# Short device call: the cases gpu_bench_all.sh did not reach (WSTS latency, halfcheetah-medium, an MPC episode).
source benchmarks/gpu_env.sh
timeout 100 python3 -m benchmarks.bench_planning --configs hopper --methods wsts --batches 1,15 --naive-batches "" --deadline-s 70 --out $OUT/planning_wsts.json
timeout 70 python3 -m benchmarks.bench_planning --configs halfcheetah-medium --methods embs,wsts --batches 15 --naive-batches "" --deadline-s 50 --out $OUT/planning_cheetah.json
timeout 110 python3 -m benchmarks.bench_mpc --preset halfcheetah-medium --physics gym --batches 15 --methods wsts --steps 1000 --chunk-steps 100 --deadline-s 100 --out $OUT/mpc_cheetah.json
