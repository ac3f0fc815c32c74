#!/usr/bin/env bash
# The benchmark suite: named cases, run in the order given, each under its own time box, each writing
# $OUT/<case>.json (incrementally: a case cut by its box keeps what it measured). The settings are those of the
# figures in RESULTS.md: hopper, TT's planning config, EM-BS, fp32, random weights at TT's size, GPU defaults.
#
#   CASES="planning mpc training" bash benchmarks/bench.sh          # on a GPU machine (carry .whl)
#   DRY=1 CASES="planning kernels" bash benchmarks/bench.sh         # print the commands only
#
# Cases:
#   planning  planner latency per MPC step, 1 and 15 contexts (bench_planning)
#   mpc       MPC env-steps/s, 15 seeds, one 100-step chunk, gym physics (bench_mpc)
#   training  training tokens/s, hopper and walker2d shapes, fp32 and bf16 (bench_training)
#   physics   the MJX step alone, gym against gym-fast, 15 envs (bench_physics)
#   kernels   kernels per planning call for an H100 / H200, compiled without a GPU (aot_kernels; needs
#             jax's CUDA plugin installed, runs on the CPU)
#   profile   kernels and kernel time per planning call from a jax.profiler trace, GPU (profile_planning)
#   levers    the planner's queued speed levers (bf16 compute, bf16 cache, split-K off, the shared base cache),
#             each beside the default, hopper 1 and 15 contexts, one process each (bench_levers; issue 35)
#   variants  issue 34's planning latency at 15 contexts per variant (EM-BS, WSTS diagonal / tree / semivariance),
#             random weights at TT's size, each of VARIANT_DATASETS' planning configs, one process each (variants.py)
#   startup   whole-process wall time of a tiny `wsts-jax evaluate` (gym halfcheetah, 1 seed, 2 steps), cold then
#             warm compilation cache, on whatever device runs it (bench_startup; issue 35's CPU targets)
# Knobs (environment): OUT (default /tmp/bench), CASE_S (each case's time box, s; default per case below),
# CONFIGS (planning/kernels/profile configs, default hopper), METHODS (default embs), BATCHES (planning/kernels/
# profile contexts, default 1,15), SEEDS (mpc, default 15), PHYSICS (mpc, default gym), TARGET (kernels, h100 or
# h200), EXTRA (more flags for every case's command, e.g. "--cache-dtype bfloat16"; planning, mpc, kernels and
# profile take the planner's --attention, --cache-dtype, --dtype and --unroll).
set -u
CASES=${CASES:-planning mpc training}
OUT=${OUT:-/tmp/bench}
CONFIGS=${CONFIGS:-hopper}; METHODS=${METHODS:-embs}; BATCHES=${BATCHES:-1,15}
SEEDS=${SEEDS:-15}; PHYSICS=${PHYSICS:-gym}; TARGET=${TARGET:-h100}; EXTRA=${EXTRA:-}
VARIANT_DATASETS=${VARIANT_DATASETS:-halfcheetah-medium-replay,walker2d-medium-replay}

command_of() {  # case -> "box_s command..."
  case $1 in
    planning) echo 200 python3 -m benchmarks.bench_planning --configs "$CONFIGS" --methods "$METHODS" \
                --batches "$BATCHES" --naive-batches= --repeats 5 --deadline-s 180 ;;
    mpc) echo 210 python3 -m benchmarks.bench_mpc --preset hopper-medium --physics "$PHYSICS" --methods "$METHODS" \
           --batches "$SEEDS" --steps 100 --chunk-steps 100 --deadline-s 200 ;;
    training) echo 120 python3 -m benchmarks.bench_training --presets hopper-medium,walker2d-medium \
                --dtypes float32,bfloat16 --repeats 3 ;;
    physics) echo 120 python3 -m benchmarks.bench_physics --env hopper --envs 15 --steps 100 ;;
    kernels) echo 300 env JAX_PLATFORMS=cpu python3 -m benchmarks.aot_kernels --configs "$CONFIGS" \
               --method "$METHODS" --batches "$BATCHES" --target "$TARGET" ;;
    levers) echo 520 python3 -m benchmarks.bench_levers ;;
    variants) echo 540 python3 -m benchmarks.variants latency --datasets "$VARIANT_DATASETS" ;;
    startup) echo 400 python3 -m benchmarks.bench_startup --runs 3 ;;
    profile) echo 240 python3 -m benchmarks.profile_planning --configs "$CONFIGS" --method "$METHODS" \
               --batches "$BATCHES" --top 25 ;;
    *) return 1 ;;
  esac
}

for case in $CASES; do
  command_of "$case" >/dev/null || {
    echo "bench.sh: unknown case '$case' (known: planning mpc training physics kernels profile levers variants startup)" >&2; exit 2; }
done
if [ "${DRY:-0}" = 1 ]; then
  for case in $CASES; do
    read -r box cmd <<<"$(command_of "$case")"
    echo "$case (${CASE_S:-$box} s): $cmd $EXTRA --out $OUT/$case.json"
  done
  exit 0
fi

if [ -d .whl ]; then source benchmarks/gpu_env.sh; else export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}; fi
mkdir -p "$OUT"
t0=$(date +%s)
for case in $CASES; do
  read -r box cmd <<<"$(command_of "$case")"
  echo "== $case ($(( $(date +%s) - t0 )) s)"
  # shellcheck disable=SC2086  # the command and EXTRA are word lists
  timeout "${CASE_S:-$box}" $cmd $EXTRA --out "$OUT/$case.json"
done
echo "done ($(( $(date +%s) - t0 )) s)"
