#!/usr/bin/env bash
# Does XLA's CUDA-graph support (command buffers around the scanned decode loop) cut the launch-bound latency?
# Same planner, same inputs, with and without the flag, in one call on one card.
source benchmarks/gpu_env.sh
timeout 75 python3 -m benchmarks.bench_planning --configs hopper --methods wsts --batches 1,15 --naive-batches "" --repeats 5 --deadline-s 45 --out $OUT/planning_wsts_default.json
XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
timeout 75 python3 -m benchmarks.bench_planning --configs hopper --methods wsts --batches 1,15 --naive-batches "" --repeats 5 --deadline-s 45 --out $OUT/planning_wsts_cmdbuf.json
