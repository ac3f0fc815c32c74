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
#       evaluation after BUDGET_S (its state saved); TOTAL_S kills it in any case. Returns <env>_run.tar.gz
#       (python -m benchmarks.campaign pack: progress, the checkpoints a level may use, a reduced state), to be
#       committed as benchmarks/results/campaign/runs/<env>_run.tar.gz.
set -u
source benchmarks/gpu_env.sh
STAGE=${STAGE:?set STAGE (policies)}
ENVS=${ENVS:?set ENVS (one env a call: python -m benchmarks.campaign next)}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}

case "$STAGE" in
policies)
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
        --train-kwargs "$SAC" --run-dir /tmp/runs --train-only > "/tmp/pol_$env.log" 2>&1
    echo "exit $?"; grep -v "^\s*$" "/tmp/pol_$env.log" | grep -v -i warning | tail -25
    python3 -m benchmarks.campaign pack "/tmp/runs/$env" "$OUT/${env}_run.tar.gz"
  done
  ls -la "$OUT"
  ;;
*) echo "campaign.sh: unknown STAGE=$STAGE (known: policies)" >&2; exit 2 ;;
esac
