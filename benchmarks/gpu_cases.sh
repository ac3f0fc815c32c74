#!/usr/bin/env bash
# Source after gpu_env.sh: `run NAME CMD...` runs one benchmark case under a time box (CASE_S, default
# ${CASE_DEFAULT_S:-120} s) with `--out $CASES_DIR/NAME.json`, then merges every case so far into $CASES_OUT,
# so a call cut short still returns what finished. Needs CASES_DIR and CASES_OUT set.
t0=$(date +%s)
mkdir -p "$CASES_DIR"
merge() { python3 -c "import glob, json, os; from wsts_jax.io import write_json_atomic
runs = {os.path.basename(f)[:-5]: json.load(open(f)) for f in sorted(glob.glob('$CASES_DIR/*.json'))}
write_json_atomic('$CASES_OUT', runs)"; }
run() { local name=$1; shift; echo "== $name ($(( $(date +%s) - t0 )) s)"
        timeout ${CASE_S:-${CASE_DEFAULT_S:-120}} "$@" --out "$CASES_DIR/$name.json"; merge; }
