#!/usr/bin/env bash
# One device call (the session's last): the fused decode kernel alone vs XLA's step, its agreement with the XLA
# planner on the GPU, its planning latency (hopper, 1 and 15 contexts), then as much of the 15-seed, 1000-step
# gym hopper MPC episode as fits, with the fused planner if it ran (else the XLA one).
set -u
source benchmarks/gpu_env.sh
timeout 80 python3 -m benchmarks.time_fused_step --rows 256,3840 --variants xla,loop4 --out $OUT/fused_step.json
timeout 70 python3 -m benchmarks.check_fused --configs hopper --dtypes float32 --batch 1 --out $OUT/check_fused.json
timeout 110 python3 -m benchmarks.bench_planning --configs hopper --methods embs --naive-batches= --repeats 5 \
    --batches 1,15 --attention fused --out $OUT/planning_fused.json
ATT=reduce
python3 -c "import json,sys; sys.exit(len(json.load(open('$OUT/planning_fused.json'))['cases']) < 2)" 2>/dev/null && ATT=fused
echo "MPC with attention=$ATT"
timeout ${MPC_S:-230} python3 -m benchmarks.bench_mpc --preset hopper-medium --physics gym --batches 15 --methods embs \
    --steps 1000 --chunk-steps 100 --deadline-s $(( ${MPC_S:-230} - 10 )) --attention $ATT --out $OUT/mpc15.json
