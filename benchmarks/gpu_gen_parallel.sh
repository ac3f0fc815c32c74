#!/usr/bin/env bash
# One device call: behaviour policies and all five D4RL-style datasets for the three envs, one process per env
# running side by side on the one GPU (each MJX step is latency-bound, so three streams share the card well).
# Each process gets a third of the GPU memory. Results merge into $OUT/gen_results.json; the policy tarballs and
# the return histograms come back too (7 files). The hdf5 files stay on the device (regenerated anywhere from
# the committed policies).
#   PHYSICS=gym-fast PPO_S=200 bash benchmarks/gpu_gen_parallel.sh
set -u
source benchmarks/gpu_env.sh
PPO_S=${PPO_S:-200}; ENVS=${ENVS:-hopper walker2d halfcheetah}; PHYSICS=${PHYSICS:-gym-fast}
MAX_T=${MAX_T:-8000000}; NUM_EVALS=${NUM_EVALS:-17}; TOTAL_S=${TOTAL_S:-560}
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-0.3}
pids=()
for env in $ENVS; do
  timeout $TOTAL_S python3 -m benchmarks.gen_datasets --out /tmp/gen_$env --envs $env --budget-s $PPO_S \
      --physics $PHYSICS --train-physics gym-fast --max-timesteps $MAX_T --num-evals $NUM_EVALS \
      --write-datasets --eval-episodes 128 > /tmp/gen_$env.log 2>&1 &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait $pid; done
for env in $ENVS; do echo "== $env"; grep -v "^\s*$" /tmp/gen_$env.log | tail -25; done
python3 - "$OUT/gen_results.json" $ENVS <<'PY'
import json, os, sys
out, envs = sys.argv[1], sys.argv[2:]
merged = {}
for env in envs:
    path = f"/tmp/gen_{env}/results.json"
    merged[env] = json.load(open(path)) if os.path.exists(path) else {"error": "no results.json"}
json.dump(merged, open(out, "w"), indent=1)
PY
for env in $ENVS; do cp /tmp/gen_$env/*_policies.tar.gz /tmp/gen_$env/*.png $OUT/ 2>/dev/null; done
ls -la /tmp/gen_*/datasets 2>/dev/null
