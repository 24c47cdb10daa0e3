# A venv for tools/device/aot_cache.py with the warp-lang, mujoco-warp and mujoco that .gpu/p4
# stages for the GPU machine (PyPI's newest may be later: the kernel cache must match the GPU's),
# over this machine's other packages:
#   bash tools/device/aot_env.sh [/tmp/aotenv] && /tmp/aotenv/bin/python tools/device/aot_cache.py
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
venv=${1:-/tmp/aotenv}
reqs=$(python tools/device/aot_cache.py --print-staged)  # warp-lang==... mujoco==... mujoco-warp==...
jv=$(echo "$reqs" | tr ' ' '\n' | sed -n 's/^mujoco==//p')
[ $(echo $reqs | wc -w) = 3 ] && [ -n "$jv" ] || { echo "staged versions incomplete ($reqs): run ../shared/gpu/stage-wheels.sh first" >&2; exit 1; }
python -m venv --system-site-packages "$venv"
# mujoco's core and studio wheels are per Python version: take this machine's from PyPI
"$venv/bin/pip" install -q --no-deps $reqs "mujoco-core==$jv" "mujoco-studio==$jv"
"$venv/bin/python" -c "import warp, mujoco, mujoco_warp; from importlib.metadata import version as v; print('$venv: warp', warp.__version__, 'mujoco', mujoco.__version__, 'mujoco-warp', v('mujoco-warp'))"
