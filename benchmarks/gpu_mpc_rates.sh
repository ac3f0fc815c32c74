#!/usr/bin/env bash
# One device call: MPC env-steps/s (planning included) for 15, 1 and 64 seeds, both planners at 15, gym-physics
# hopper, TT's hopper planning config, fp32 unless a suffix says otherwise, random weights; one 100-step chunk per
# case (a rate, not a whole episode: every step of the rollout has the same fixed-shape cost). Compile timed apart.
# Results under $OUT.
# CASES picks and orders the cases (default: embs15 wsts15 embs1 embs64), e.g. CASES="wsts15 embs1". Suffixes,
# in any combination after the seed count: "bf" stores the KV cache in bf16 (embs15bf), "L" plans with the Pallas
# layers and unrolled token loops (embs15L: --attention fused_layers --unroll 0), "F" steps the gym-fast physics
# (Gymnasium's model with MJX's solver capped at 8 + 8 iterations; embs15F, embs1LbfF), "H" plans with the model
# computing in bf16, its cache too (embs15HF: --dtype bfloat16, what --plan-compute-dtype bfloat16 does).
set -u
source benchmarks/gpu_env.sh
M="python3 -m benchmarks.bench_mpc --preset hopper-medium --steps 100 --chunk-steps 100"
for case in ${CASES:-embs15 wsts15 embs1 embs64}; do
  method=${case%%[0-9]*}; rest=${case#$method}; seeds=${rest%%[a-zA-Z]*}; flags=${rest#$seeds}; extra=()
  [[ $method =~ ^(embs|wsts)$ && $seeds =~ ^[0-9]+$ && $flags =~ ^(bf|H|L|F)*$ ]] || {
    echo "bad case '$case': expected embs|wsts, a seed count, then any of the suffixes bf, H, L, F" >&2; exit 2; }
  case $flags in *bf*) extra+=(--cache-dtype bfloat16) ;; esac
  case $flags in *H*) extra+=(--dtype bfloat16) ;; esac
  case $flags in *L*) extra+=(--attention fused_layers --unroll 0) ;; esac
  case $flags in *F*) extra+=(--physics gym-fast) ;; *) extra+=(--physics gym) ;; esac
  box=$(( seeds >= 64 ? 200 : 150 ))  # compile is ~60 s on an H200, plus imports and the chunk
  echo "== $case ($(date +%T))"
  timeout $(( box + 10 )) $M --methods $method --batches $seeds --deadline-s $box "${extra[@]}" --out $OUT/mpc_rate_$case.json
done
