#!/usr/bin/env bash
# Fetch, on this machine, the Python 3.12 x86-64 wheels that a GPU machine's image lacks into .whl/ (about 20 MB, slimmed),
# for gpu_env.sh to install there. The image has jax, flax, optax, numpy, scipy, etils, orbax-checkpoint, ...
# but not the physics stack: mujoco, mujoco-mjx, brax, jaxopt, gymnasium and the needs of theirs it lacks
# (brax's web viewer, flask, is not needed). mujoco, mujoco-mjx, brax, jaxopt and gymnasium take
# pyproject.toml's requirements, so the wheels match what `pip install -e .` gets. Keep .whl/ out of git
# (`echo /.whl/ >> .git/info/exclude`). An existing .whl/ is left as it is unless FORCE=1.
#   bash benchmarks/fetch_wheels.sh && ls .whl
set -euo pipefail
cd "$(dirname "$0")/.."
if ls .whl/*.whl >/dev/null 2>&1 && [ "${FORCE:-0}" != 1 ]; then
  echo ".whl/ already holds $(ls .whl/*.whl | wc -l) wheels (FORCE=1 fetches again)"; exit 0
fi
rm -rf .whl && mkdir .whl
pinned=$(python3 - <<'EOF'
import re, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
wanted = {"mujoco", "mujoco-mjx", "brax", "jaxopt", "gymnasium"}
found = [d.replace(" ", "") for d in deps if re.split(r"[<>=!~\[;]", d, maxsplit=1)[0].strip() in wanted]
assert len(found) == len(wanted), f"pyproject.toml lacks some of {sorted(wanted)}: {found}"
print(" ".join(found))
EOF
)
# Only what importing mujoco, mjx, brax's envs and training parts needs: pyopengl (rendering), websockets and
# tensorboardx (brax's viewer and logging) stay behind, 3.4 MB less in the 64 MiB that travels to a call.
extra="glfw trimesh ml-collections farama-notifications importlib-resources flatbuffers"
platforms="--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64
           --platform manylinux2014_x86_64 --platform manylinux1_x86_64"
# shellcheck disable=SC2086
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp $platforms \
    -d .whl $pinned $extra
python3 benchmarks/slim_wheels.py .whl  # what simulation never loads leaves mujoco's and mjx's wheels
ls .whl
du -sh .whl
