#!/usr/bin/env bash
# The campaign (issue 33) on one GPU machine, one stage per device call, each inside the 10-minute call limit.
# Carry .whl (bash benchmarks/fetch_wheels.sh). What a stage returns in $OUT goes into the repo
# (benchmarks/results/campaign/), so that the next call, in any session, goes on from there.
#
#   STAGE=policies ENVS=hopper MAX_T=3000000 NUM_EVALS=91 bash benchmarks/campaign.sh
#       Behaviour policies: the resumable SAC loop (wsts_jax.behavior.sac) in gym-fast physics, one env a call
#       (python -m benchmarks.campaign next prints the settings). The run goes on from /tmp/runs/<env> when this
#       (warm) machine holds its state from an earlier call, else from the committed
#       benchmarks/results/campaign/runs/<env>_run.tar.gz, else it starts. Training stops at the first
#       evaluation after BUDGET_S, or at the first whose return is STOP_RETURN or more (its state saved);
#       TOTAL_S kills it in any case. Returns <env>_run.tar.gz
#       (python -m benchmarks.campaign pack: progress, the checkpoints a level may use, a reduced state), to be
#       committed as benchmarks/results/campaign/runs/<env>_run.tar.gz.
#
#   STAGE=levels ENVS=hopper bash benchmarks/campaign.sh       (STAGE="policies levels": both, levels on this call's run)
#       The D4RL levels of a committed run (runs/<env>_run.tar.gz, or RUN_ARCHIVE=...): random / medium / expert
#       over 128 episodes in gym physics, the policy tree. Returns <env>_policies.tar.gz, <env>_returns.png and
#       levels_results.json (ship the tree as wsts_jax/assets/policies/<env>/).
#
#   STAGE=tt NAME=hopper-medium-replay TT_BUDGET_S=420 bash benchmarks/campaign.sh
#       One TT: the dataset generated from the shipped policies (wsts-jax generate, D4RL's size; its sha256 must
#       equal the one in results/campaign/datasets.json when that records it), then TT's config trained for
#       TT_BUDGET_S more seconds (STAGE="tt plan": then plan with it in the same call), resumed from this
#       machine's /tmp/tt/<NAME> or from the committed
#       results/campaign/models/<NAME>/train_state.tgz.part-*; the model is exported with its weights rounded to
#       PARAMS_DTYPE (default bfloat16: nine committed models in ~24 MB, not 48; calibration.json records the
#       float32 model's NLL beside the rounded one's). Returns <NAME>_model.tar.gz (the exported model
#       at the step reached: model.json, discretizer, params, calibration, train.json, metrics) and the training
#       state in parts of 15 MiB (<NAME>_state.tgz.part-aa, ...), and <NAME>_dataset.json (the file's sha256).
#       EXPORT_AT=10% (or a step): end at that milestone of the full schedule and export (the training-length
#       study); a later stage of the call (STAGE="tt plan") runs only when the model reached it or the schedule's
#       end, not when TT_BUDGET_S cut it short. VARIANT=-bf16 TT_FLAGS="--model-dtype bfloat16": a second model of
#       the same dataset, in models/<NAME><VARIANT>/. STAGE="plan tt" plans the committed model, then trains on
#       (for what is left of CALL_S).
#
#   STAGE=plan NAME=hopper-medium-replay PLANNER=wsts DELTAS=0.001,0.01,0.1,0.5,1,2,5 TAG=sweep bash benchmarks/campaign.sh
#       15 seeds x 1000 MPC steps of a committed model (results/campaign/models/<NAME>/), the deltas vmapped
#       (PLANNER="embs wsts": one after the other, in the call's time);
#       EVAL_FLAGS adds planner options (e.g. "--plan-covariance tree"). Returns <NAME>_<PLANNER>_<TAG>*.json,
#       each with the commit (pass COMMIT=$(git rev-parse HEAD): the machine's copy has no .git), the model's
#       and the dataset's digests. A plan longer than the call (walker2d's horizon 20 over a delta sweep) stops
#       resumably PLAN_MARGIN_S before the call's limit and returns its state instead
#       (<NAME>_<PLANNER>_<TAG>_planstate.tgz.part-*, landed in results/campaign/plan_state/); the same command
#       goes on from there, on a warm machine from its own /tmp/plan.
#
#   python -m benchmarks.campaign land /work/.device/N   # (here) every returned file into its committed place
set -u
source benchmarks/gpu_env.sh
STAGE=${STAGE:?set STAGE (policies, levels, tt or plan; several, space-separated, run in turn)}
CAMPAIGN=benchmarks/results/campaign
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
# Several stages in one call (STAGE="policies levels"): a later stage starts only with LATER_MIN_S of CALL_S left,
# and its time box is what is left.
CALL_S=${CALL_S:-570}; LATER_MIN_S=${LATER_MIN_S:-240}
first_stage=1

failed=0  # a stage that could not do its work (a plan with no result) skips the later ones
for stage in $STAGE; do
if [ "$failed" = 1 ]; then echo "== $stage: skipped, an earlier stage did not finish its work"; break; fi
if [ "$first_stage" != 1 ]; then
  left=$((CALL_S - SECONDS))
  if [ "$left" -lt "$LATER_MIN_S" ]; then echo "== $stage: skipped, ${left} s left of CALL_S=$CALL_S"; break; fi
  TOTAL_S=$left
  # a later tt stage trains for what is left, less the start, the calibration, the export and the packing
  TT_BUDGET_S=$(( left - 150 < ${TT_BUDGET_S:-420} ? left - 150 : ${TT_BUDGET_S:-420} ))
fi
first_stage=0
case "$stage" in
policies)
  ENVS=${ENVS:?set ENVS (one env a call: python -m benchmarks.campaign next)}
  # The levels (random / medium / expert over 128 episodes, the policy tree) are made afterwards on any machine:
  #   python -m benchmarks.gen_datasets --envs hopper --algo sac --from-run RUNS --physics gym --out DIR
  TOTAL_S=${TOTAL_S:-540}; BUDGET_S=${BUDGET_S:-$((TOTAL_S - 100))}
  MAX_T=${MAX_T:?set MAX_T: num_timesteps of the run, the same in every call}
  NUM_EVALS=${NUM_EVALS:?set NUM_EVALS: the same in every call of a run}
  # NUM_ENVS env steps, then UPDATES gradient steps, per training step. The physics step is latency-bound
  # (hopper's and walker2d's RK4 most of all), so more envs a step cost little more wall time.
  NUM_ENVS=${NUM_ENVS:-128}; UPDATES=${UPDATES:-128}
  SAC=${SAC:-"{\"num_envs\": $NUM_ENVS, \"grad_updates_per_step\": $UPDATES, \"batch_size\": 256,
    \"min_replay_size\": 8192, \"max_replay_size\": 1048576, \"reward_scaling\": 1.0, \"discounting\": 0.99,
    \"learning_rate\": 0.0003, \"num_eval_envs\": 64}"}
  export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-0.5}
  mkdir -p /tmp/runs
  for env in $ENVS; do
    committed=benchmarks/results/campaign/runs/${env}_run.tar.gz
    if [ -f "/tmp/runs/$env/state/LATEST.json" ]; then
      echo "== $env: going on from this machine's state in /tmp/runs/$env"
    elif [ -f "$committed" ]; then
      echo "== $env: going on from $committed"; python3 -m benchmarks.campaign unpack "$committed" /tmp/runs
    else
      echo "== $env: a new run"; rm -rf "/tmp/runs/$env"
    fi
    timeout "$TOTAL_S" python3 -m benchmarks.gen_datasets --out "/tmp/pol_$env" --envs "$env" --algo sac \
        --train-physics gym-fast --max-timesteps "$MAX_T" --num-evals "$NUM_EVALS" --budget-s "$BUDGET_S" \
        --train-kwargs "$SAC" --run-dir /tmp/runs --train-only ${STOP_RETURN:+--stop-return "$STOP_RETURN"} > "/tmp/pol_$env.log" 2>&1
    echo "exit $?"; grep -v "^\s*$" "/tmp/pol_$env.log" | grep -v -i warning | tail -25
    python3 -m benchmarks.campaign pack "/tmp/runs/$env" "$OUT/${env}_run.tar.gz"
  done
  ls -la "$OUT"
  ;;
levels)
  ENVS=${ENVS:?set ENVS}
  mkdir -p /tmp/levels_runs
  for env in $ENVS; do
    archive=${RUN_ARCHIVE:-$CAMPAIGN/runs/${env}_run.tar.gz}
    [ -z "${RUN_ARCHIVE:-}" ] && [ -f "$OUT/${env}_run.tar.gz" ] && archive=$OUT/${env}_run.tar.gz  # this call's
    python3 -m benchmarks.campaign unpack "$archive" /tmp/levels_runs || exit 1
    timeout "${TOTAL_S:-540}" python3 -m benchmarks.gen_datasets --out "$OUT" --envs "$env" --algo sac \
        --from-run /tmp/levels_runs --physics gym --eval-episodes 128 2>&1 | grep -v -i warning | tail -20
    [ -f "$OUT/results.json" ] && mv "$OUT/results.json" "$OUT/${env}_levels_results.json"
  done
  ls -la "$OUT"
  ;;
tt)
  NAME=${NAME:?set NAME, e.g. hopper-medium-replay}; env=${NAME%%-*}; kind=${NAME#*-}
  TT_BUDGET_S=${TT_BUDGET_S:-420}
  data=/tmp/data/$NAME.hdf5; model=/tmp/tt/$NAME; mkdir -p /tmp/data /tmp/tt
  if [ ! -f "$data" ]; then
    python3 -m wsts_jax.cli --no-compile-cache generate --env "$env" --dataset "$kind" --out "$data" 2>&1 \
        | grep -v -i warning | tail -3
  fi
  python3 -m benchmarks.campaign digest "$NAME" "$data" > "/tmp/${NAME}_dataset.json" || exit 1
  cat "/tmp/${NAME}_dataset.json"; cp "/tmp/${NAME}_dataset.json" "$OUT/"
  # VARIANT: a second model of the same dataset (e.g. VARIANT=-bf16 TT_FLAGS="--model-dtype bfloat16")
  mname=$NAME${VARIANT:-}; model=/tmp/tt/$mname
  committed=$CAMPAIGN/models/$mname
  if [ ! -d "$model/train_state" ] && ls "$committed"/train_state.tgz.part-* >/dev/null 2>&1; then
    echo "== $mname: going on from $committed"; mkdir -p "$model"; cat "$committed"/train_state.tgz.part-* | tar -xz -C "$model"
    cp "$committed"/train.json "$committed"/metrics.jsonl "$model"/ 2>/dev/null
  fi
  preset=(--preset "${PRESET-$NAME}"); [ -z "${PRESET-$NAME}" ] && preset=()
  timeout "${TOTAL_S:-560}" python3 -m wsts_jax.cli train --dataset "$data" --out "$model" "${preset[@]}" \
      --time-budget-s "$TT_BUDGET_S" --params-dtype "${PARAMS_DTYPE:-bfloat16}" --no-progress \
      ${EXPORT_AT:+--export-at "$EXPORT_AT"} ${TT_FLAGS:-} 2>&1 | grep -v -i warning | tail -12
  (cd "$model" && tar -czf "$OUT/${mname}_model.tar.gz" --exclude=train_state .)
  (cd "$model" && tar -cz train_state | split -b 15M - "$OUT/${mname}_state.tgz.part-")
  ls -la "$OUT"
  # STAGE="tt plan": plan with the model just trained, when it is the run's end or the EXPORT_AT milestone
  # (not one a time budget cut short)
  if python3 -m benchmarks.campaign reached "$model"; then MODEL=${MODEL:-$model}; else failed=1; fi
  ;;
plan)
  NAME=${NAME:?set NAME}; PLANNER=${PLANNER:?set PLANNER (embs, wsts, or both: "embs wsts")}; TAG=${TAG:-default}
  if [ ! -f "${MODEL:-$CAMPAIGN/models/$NAME}/model.json" ]; then
    echo "== plan: no model to plan with (${MODEL:-$CAMPAIGN/models/$NAME})"; failed=1; continue
  fi
  mkdir -p /tmp/plan
  deltas=(); [ -n "${DELTAS:-}" ] && deltas=(--deltas "$DELTAS")
  preset=(--preset "${PRESET-$NAME}"); [ -z "${PRESET-$NAME}" ] && preset=()
  for planner in $PLANNER; do  # one evaluate a planner, each inside what is left of CALL_S
    limit=$((CALL_S - SECONDS)); [ "$limit" -gt "${TOTAL_S:-560}" ] && limit=${TOTAL_S:-560}
    if [ "$limit" -lt 150 ]; then echo "== plan $planner: skipped, ${limit} s left of CALL_S=$CALL_S"; failed=1; break; fi
    run=${NAME}_${planner}_${TAG}; out=/tmp/plan/$run.json
    # a planner whose complete result is committed (a call that stopped in a later planner) is not run again
    if python3 -m benchmarks.campaign finished "$run"; then echo "== plan $run: its complete result is committed"; continue; fi
    # an unfinished plan goes on: from this (warm) machine's state, else from the committed parts
    if [ ! -d "$out.state" ] && ls "$CAMPAIGN/plan_state/${run}_planstate.tgz.part-"* >/dev/null 2>&1; then
      echo "== plan $run: going on from $CAMPAIGN/plan_state/"
      cat "$CAMPAIGN/plan_state/${run}_planstate.tgz.part-"* | tar -xz -C /tmp/plan
    fi
    # stop (resumably) before the call's limit, then return the state (PLAN_MARGIN_S: start-up and packing; evaluate
    # stops where one more chunk would pass its budget)
    timeout "$limit" python3 -m wsts_jax.cli evaluate --model "${MODEL:-$CAMPAIGN/models/$NAME}" "${preset[@]}" \
        --planner "$planner" "${deltas[@]}" --out "$out" --no-progress \
        --time-budget-s $((limit - ${PLAN_MARGIN_S:-75})) ${EVAL_FLAGS:-} > "/tmp/plan/$run.log" 2>&1
    rc=$?; grep -v -i warning "/tmp/plan/$run.log" | tail -12
    if [ "$rc" != 0 ] && [ "$rc" != 124 ]; then  # 124: timeout's kill; the state of the last chunk stays
      echo "== plan $run: evaluate failed (exit $rc, above); nothing returned for it"; failed=1; break
    fi
    if [ -d "$out.state" ]; then
      (cd /tmp/plan && tar -cz "$run.json.state" | split -b 15M - "$OUT/${run}_planstate.tgz.part-")
      python3 -m benchmarks.campaign plan-record "$OUT/${run}_planstate.json" --run="$run" --planner="$planner" \
          --tag="$TAG" --deltas="${DELTAS:-}" --eval-flags="${EVAL_FLAGS:-}" --model="${MODEL:-}" --preset="${PRESET-$NAME}"
      echo "== plan $run: stopped by its time budget (exit $rc), its state returned (the same command goes on)"
      failed=1; ls -la "$OUT"; break
    fi
    for f in /tmp/plan/"${run}"*.json; do
      [ -f "$f" ] || { echo "== plan: evaluate wrote no result (above)"; failed=1; break; }
      python3 -m benchmarks.campaign annotate "$f" "${MODEL:-$CAMPAIGN/models/$NAME}" --commit "${COMMIT:-unknown}" \
          --dataset-record "/tmp/${NAME}_dataset.json"
      cp "$f" "$OUT/"
    done
  done
  ls -la "$OUT"
  ;;
*) echo "campaign.sh: unknown stage $stage (known: policies, levels, tt, plan)" >&2; exit 2 ;;
esac
done
