#!/usr/bin/env bash
# Behaviour policies (Brax SAC, D4RL's algorithm, 150k env steps) and their levels on a CPU, one env at a time,
# in gym-fast physics; with DATASETS=1 also the five datasets at 100k transitions (200k medium-expert).
# This made the policies shipped in wsts_jax/assets/policies (benchmarks/RESULTS.md, "Behaviour policies").
#   DATASETS=1 bash benchmarks/cpu_gen.sh /tmp/gen hopper
#   bash benchmarks/cpu_gen.sh /tmp/gen halfcheetah walker2d
set -eu
out=$1; shift
extra=()
if [ "${DATASETS:-0}" = 1 ]; then
  extra=(--write-datasets --n-random 100000 --n-medium 100000 --n-expert 100000 --n-replay 100000 --n-streams 100)
fi
for env in "$@"; do
  python -m benchmarks.gen_datasets --out "$out/$env" --envs "$env" --algo sac \
    --physics gym-fast --train-physics gym-fast --max-timesteps 150000 --num-evals 16 --budget-s 100000 \
    --train-kwargs '{"num_envs": 16, "grad_updates_per_step": 8, "batch_size": 256, "min_replay_size": 4096,
                     "reward_scaling": 1.0, "discounting": 0.99, "learning_rate": 0.0003, "num_eval_envs": 16}' \
    --eval-episodes 128 "${extra[@]}"
done
