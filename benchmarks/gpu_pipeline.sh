#!/usr/bin/env bash
# One device call, the whole study on one generated dataset (default halfcheetah medium-replay, gym physics):
# behaviour policy (Brax PPO) -> D4RL-style dataset -> TT training (time-boxed) -> EM-BS and WSTS, 15 seeds x
# 1000 MPC steps each. Every stage is time-boxed and writes its outputs to $OUT as it goes.
#   ENV=halfcheetah KIND=medium-replay PRESET=halfcheetah-medium-replay bash benchmarks/gpu_pipeline.sh
set -u
source benchmarks/gpu_env.sh
ENV=${ENV:-halfcheetah}; KIND=${KIND:-medium-replay}; PRESET=${PRESET:-halfcheetah-medium-replay}
W=/tmp/pipeline; rm -rf $W; mkdir -p $W
t0=$(date +%s)
timeout 175 python3 -m benchmarks.gen_datasets --out $W/gen --envs $ENV --budget-s 90 --write-datasets \
    --kinds $KIND --n-replay 200000 --n-medium 200000 --eval-episodes 128 --deadline-s 60
cp $W/gen/results.json $OUT/gen_results.json 2>/dev/null; cp $W/gen/*_policies.tar.gz $W/gen/*.png $OUT/ 2>/dev/null
D=$(ls $W/gen/datasets/*.hdf5 2>/dev/null | head -1)
echo "dataset: $D ($(( $(date +%s) - t0 )) s)"
[ -n "$D" ] || exit 1
timeout 150 python3 -m wsts_jax.cli train --dataset "$D" --out $W/model --preset $PRESET --no-progress \
    --time-budget-s 100 --train-steps-per-call 250 --train-checkpoint-every 100000 2>&1 | grep -v Warn
cp $W/model/metrics.jsonl $OUT/train_metrics.jsonl; cp $W/model/calibration.json $OUT/ 2>/dev/null
tar czf $OUT/model.tar.gz -C $W model --exclude model/train_state
echo "trained ($(( $(date +%s) - t0 )) s)"
for P in wsts embs; do
  timeout 120 python3 -m wsts_jax.cli evaluate --model $W/model --planner $P --preset $PRESET --seeds 15 \
      --chunk-steps 100 --dataset-name gen-$PRESET --out $OUT/gen-$PRESET.$P.json --no-progress
  echo "evaluated $P ($(( $(date +%s) - t0 )) s)"
done
