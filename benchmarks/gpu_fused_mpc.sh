#!/usr/bin/env bash
# One device call (fits the 10-minute limit) for a session with little device time: 0. does the fused Pallas decode
# compile in time (kernel alone against XLA's step)? If so, 1. hopper planning latency, fused vs XLA (fp32, 1 and 15
# contexts, same card). 2. The whole 15-seed, 1000-step gym-hopper MPC episode (EM-BS, fp32) with the faster decode,
# in whatever time is left. Results under $OUT.
set -u
source benchmarks/gpu_env.sh
B="python3 -m benchmarks.bench_planning --configs hopper --methods embs --naive-batches= --repeats 5"
ATT=reduce
timeout 100 python3 -m benchmarks.time_fused_step --rows 256 --variants loop8,xla --out $OUT/fused_step.json
if grep -q '"loop8"' $OUT/fused_step.json 2>/dev/null; then
  timeout 110 $B --batches 1,15 --attention fused --out $OUT/planning_fused.json
  timeout 100 $B --batches 1,15 --attention reduce --out $OUT/planning_reduce.json
  ATT=$(python3 -c "
import json
def at15(f):
    try:
        return [c['median_s'] for c in json.load(open(f))['cases'] if c['batch'] == 15][0]
    except Exception:
        return float('inf')
print('fused' if at15('$OUT/planning_fused.json') < at15('$OUT/planning_reduce.json') else 'reduce')")
fi
LEFT=$((590 - SECONDS))
echo "MPC with attention=$ATT, $LEFT s left"
timeout $LEFT python3 -m benchmarks.bench_mpc --preset hopper-medium --physics gym --batches 15 --methods embs \
    --steps 1000 --chunk-steps 100 --deadline-s $((LEFT - 30)) --attention $ATT --out $OUT/mpc15.json
