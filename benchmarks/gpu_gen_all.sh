#!/usr/bin/env bash
# One device call: behaviour policies (Brax PPO, time-boxed) and all five D4RL-style datasets per env, gym physics.
# The hdf5 files stay on the device (they are regenerated anywhere from the committed policies); results.json,
# the policy tarballs and the return histograms come back in $OUT.
#   PPO_S=110 ENVS=hopper,halfcheetah,walker2d bash benchmarks/gpu_gen_all.sh
set -u
source benchmarks/gpu_env.sh
PPO_S=${PPO_S:-110}; ENVS=${ENVS:-hopper,halfcheetah,walker2d}; DEADLINE_S=${DEADLINE_S:-380}
timeout ${TOTAL_S:-570} python3 -m benchmarks.gen_datasets --out /tmp/gen --envs $ENVS --budget-s $PPO_S \
    --write-datasets --eval-episodes 128 --deadline-s $DEADLINE_S
cp /tmp/gen/results.json /tmp/gen/*_policies.tar.gz /tmp/gen/*.png $OUT/ 2>/dev/null
ls -la /tmp/gen /tmp/gen/datasets 2>/dev/null
