#!/usr/bin/env bash
# One device call, the whole study on one generated dataset (default halfcheetah medium-replay):
# behaviour policy (the one shipped for $ENV if any, else Brax PPO trained here) -> D4RL-style dataset ->
# TT training (time-boxed) -> EM-BS and WSTS, 15 seeds x 1000 MPC steps each. Every stage is time-boxed
# (seconds below, overridable); at most 8 files go to $OUT (the device returns 8): gen_results.json, policies
# tarball, returns plot, model.tar.gz (with metrics and calibration), the two result JSONs, results.tar.gz, plus
# the caller's log. (TRAIN_S counts the compile; training's outer time box adds TRAIN_MARGIN_S, default 80 s, for
# start-up, the calibration and the export. On a CPU dry run pass STEPS_PER_CALL=5, since the time budget is
# checked between compiled calls, and TRAIN_MARGIN_S=400: a CPU took 90 s beyond a 30 s budget, 2026-12-18.)
#   ENV=halfcheetah PRESET=halfcheetah-medium-replay PPO_S=90 TRAIN_S=100 EVAL_S=120 bash benchmarks/gpu_pipeline.sh
# The evaluations' resume state goes to $OUT/results.tar.gz after each planner. A later call goes on where one that
# was cut stopped: FROM=<a folder of the working tree holding that call's model.tar.gz and results.tar.gz> skips
# the dataset and the training, and each evaluation resumes from its saved state (or is found complete).
set -u
source benchmarks/gpu_env.sh
ENV=${ENV:-halfcheetah}; KIND=${KIND:-medium-replay}; PRESET=${PRESET:-halfcheetah-medium-replay}
PPO_S=${PPO_S:-90}; TRAIN_S=${TRAIN_S:-100}; EVAL_S=${EVAL_S:-120}; N_REPLAY=${N_REPLAY:-200000}
W=/tmp/pipeline; rm -rf $W; mkdir -p $W
t0=$(date +%s)
if [ -n "${FROM:-}" ]; then
  tar xzf "$FROM/model.tar.gz" -C $W && cp "$FROM/model.tar.gz" $OUT/
  [ -f "$FROM/results.tar.gz" ] && tar xzf "$FROM/results.tar.gz" -C $W
  echo "resuming from $FROM: $(ls $W/results 2>/dev/null | tr '\n' ' ')"
elif [ -d "wsts_jax/assets/policies/$ENV" ]; then  # the shipped behaviour policies: no training needed
  D=$W/data/$ENV-$KIND.hdf5
  timeout $((PPO_S + 85)) python3 -m wsts_jax.cli generate --env $ENV --dataset $KIND --n $N_REPLAY --out $D
  [ -f "$D" ] || D=
else
  timeout $((PPO_S + 85)) python3 -m benchmarks.gen_datasets --out $W/gen --envs $ENV --budget-s $PPO_S \
      --write-datasets --kinds $KIND --n-replay $N_REPLAY --n-medium $N_REPLAY --eval-episodes 100 --deadline-s 60
  cp $W/gen/results.json $OUT/gen_results.json 2>/dev/null; cp $W/gen/*_policies.tar.gz $W/gen/*.png $OUT/ 2>/dev/null
  D=$(ls $W/gen/datasets/*.hdf5 2>/dev/null | head -1)
fi
if [ -z "${FROM:-}" ]; then
  echo "dataset: $D ($(( $(date +%s) - t0 )) s)"
  [ -n "$D" ] || exit 1
  timeout $((TRAIN_S + ${TRAIN_MARGIN_S:-80})) python3 -m wsts_jax.cli train --dataset "$D" --out $W/model \
      --preset $PRESET --no-progress --time-budget-s $TRAIN_S --train-steps-per-call ${STEPS_PER_CALL:-250} \
      --train-checkpoint-every 100000
  tar czf $OUT/model.tar.gz -C $W --exclude model/train_state model
  echo "trained ($(( $(date +%s) - t0 )) s)"
fi
for P in wsts embs; do
  timeout $EVAL_S python3 -m wsts_jax.cli evaluate --model $W/model --planner $P --preset $PRESET --seeds 15 \
      --chunk-steps 100 --dataset-name gen-$PRESET --out $W/results/gen-$PRESET.$P.json --no-progress
  cp $W/results/gen-$PRESET.$P.json $OUT/ 2>/dev/null  # (partial if the time box cut it: "complete": false)
  tar czf $OUT/results.tar.gz -C $W results  # with the resume state of a cut evaluation
  echo "evaluated $P ($(( $(date +%s) - t0 )) s)"
done
