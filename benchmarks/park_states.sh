#!/usr/bin/env bash
# The device copies the whole working tree (64 MiB at most with what `run` carries), and each model's training
# state in benchmarks/results/campaign/models/<name>/train_state.tgz.part-* is ~31 MB: park the states a call
# does not need (every model's but KEEP's) outside the tree before the call, and put them back after it.
#
#   bash benchmarks/park_states.sh [KEEP]      # e.g. KEEP=walker2d-medium-replay for its tt call; none: park all
#   bash benchmarks/park_states.sh --restore   # put every parked state back (git status is clean again); a
#                                              # part a landed call wrote meanwhile is kept, not overwritten
set -eu
models=benchmarks/results/campaign/models
parked=${PARKED:-/tmp/parked_states}
if [ "${1:-}" = "--restore" ]; then
  [ -d "$parked" ] && (cd "$parked" && find . -type f -print0 | while IFS= read -r -d '' f; do
    f=${f#./}; dest="$OLDPWD/$models/$f"; mkdir -p "$(dirname "$dest")"
    if [ -e "$dest" ]; then echo "kept the tree's newer $models/$f (the parked one stays in $parked)";
    else mv "$f" "$dest"; fi; done)
  echo "restored from $parked"
else
  keep=${1:-}
  for part in "$models"/*/train_state.tgz.part-*; do
    [ -f "$part" ] || continue
    name=$(basename "$(dirname "$part")")
    [ "$name" = "$keep" ] && continue
    mkdir -p "$parked/$name"; mv "$part" "$parked/$name/"
  done
  echo "parked in $parked: $(ls "$parked" 2>/dev/null | tr '\n' ' ')"
fi
echo "the tree: $(du -sm --exclude=.git . | cut -f1) MB (with .whl)"
