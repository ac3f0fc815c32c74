#!/usr/bin/env bash
# One device call: planning latency, MPC episode time, training throughput. Each stage time-boxed; every stage
# writes its JSON incrementally to $OUT, so a stage cut by its timeout keeps what it measured.
source benchmarks/gpu_env.sh
timeout 190 python3 -m benchmarks.bench_planning --configs hopper --batches 1,15,64 --deadline-s 150 --out $OUT/planning_hopper.json
timeout 170 python3 -m benchmarks.bench_mpc --batches 15 --methods wsts,embs --deadline-s 120 --out $OUT/mpc.json
timeout 80 python3 -m benchmarks.bench_training --dtypes float32,bfloat16 --presets hopper-medium,walker2d-medium --repeats 3 --out $OUT/training.json
timeout 100 python3 -m benchmarks.bench_planning --configs walker2d-medium,halfcheetah-medium --batches 15,1 --naive-batches "" --deadline-s 70 --out $OUT/planning_other.json
