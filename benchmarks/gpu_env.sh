#!/usr/bin/env bash
# Source on a GPU machine whose image lacks some of our dependencies: installs the wheels carried in .whl/
# (Python 3.12, see benchmarks/RESULTS.md) whose module is not importable there, into /tmp/site.
set -u
mkdir -p /tmp/site
missing=()
wheels=()
for whl in .whl/*.whl; do [ -f "$whl" ] && wheels+=("$whl"); done
if [ ${#wheels[@]} -eq 0 ]; then
  echo "gpu_env.sh: no wheels in $PWD/.whl/ (expected the Python 3.12 wheels of mujoco, mujoco-mjx, brax, jaxopt," \
       "gymnasium and their needs): run 'bash benchmarks/fetch_wheels.sh' where pip works, and carry .whl" >&2
fi
for whl in "${wheels[@]}"; do
  dist=$(basename "$whl" | cut -d- -f1)
  mod=$(echo "$dist" | tr 'A-Z' 'a-z')
  case "$mod" in
    mujoco_mjx) mod="mujoco.mjx" ;; pyopengl) mod="OpenGL" ;; orbax_checkpoint) mod="orbax.checkpoint" ;;
    tensorboardx) mod="tensorboardX" ;; farama_notifications) mod="farama_notifications" ;;
  esac
  python3 -c "import $mod" >/dev/null 2>&1 || missing+=("$whl")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}"
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "${missing[@]}"
fi
export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1
python3 -c "import mujoco.mjx, brax.envs, jaxopt" 2>&1 | grep -v -i "warp" | grep . \
  && echo "gpu_env.sh: the physics stack does not import (above); the wheels in .whl/ are broken" >&2
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 -c "import jax, flax, optax; print('jax', jax.__version__, 'flax', flax.__version__, 'optax', optax.__version__, jax.devices())"
