#!/usr/bin/env bash
# Is MJX dataset generation run-to-run identical on this GPU? Two generations of a 30k-transition
# halfcheetah-medium-replay without XLA's deterministic ops, two as `wsts-jax generate` makes them by default
# (with them), then where they differ.
#   bash benchmarks/check_determinism.sh      (on the device, carry .whl)
source benchmarks/gpu_env.sh >/dev/null 2>&1
gen() { # $1 label, rest env
  local label=$1; shift
  local t0=$SECONDS
  env "$@" python3 -m wsts_jax.cli --no-compile-cache generate --env halfcheetah --dataset medium-replay --n 30000 --out /tmp/d_$label.hdf5 >/tmp/log_$label 2>&1 || tail -5 /tmp/log_$label
  python3 - /tmp/d_$label.hdf5 $label $((SECONDS-t0)) <<'PY'
import hashlib, sys, h5py, numpy as np
p, label, s = sys.argv[1:]
h = hashlib.sha256(open(p, 'rb').read()).hexdigest()[:16]
with h5py.File(p) as f:
    o = np.asarray(f['observations']); r = np.asarray(f['rewards'])
print(f"{label}: sha {h} wall {s}s obs_sum {o.sum():.9g} rew_sum {r.sum():.9g} obs0 {o[1000].tolist()[:3]}", flush=True)
PY
}
gen plain1 XLA_FLAGS=--xla_gpu_deterministic_ops=false  # generate's own default is deterministic
gen plain2 XLA_FLAGS=--xla_gpu_deterministic_ops=false
gen det1
gen det2
python3 - <<'PY'
import h5py, numpy as np
a = {k: np.asarray(h5py.File(f'/tmp/d_{k}.hdf5')['observations']) for k in ['plain1','plain2','det1','det2']}
for x,y in [('plain1','plain2'),('det1','det2'),('plain1','det1')]:
    d = np.abs(a[x]-a[y]).max(axis=1); i = np.nonzero(d>0)[0]
    print(x, y, 'rows differing', len(i), 'first', i[:1].tolist(), 'max', d.max())
PY
