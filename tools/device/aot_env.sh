# A venv for tools/device/aot_cache.py with the warp-lang, mujoco-warp and mujoco that .gpu/p4
# stages for the GPU machine (PyPI's newest may be later: the kernel cache must match the GPU's),
# over this machine's other packages:
#   bash tools/device/aot_env.sh [/tmp/aotenv] && /tmp/aotenv/bin/python tools/device/aot_cache.py
set -euo pipefail
venv=${1:-/tmp/aotenv}
p4=.gpu/p4
[ -f $p4/warp.name ] || { echo "$p4/warp.name missing: run ../shared/gpu/stage-wheels.sh first" >&2; exit 1; }
ver() { ls $p4/wheels/$1-[0-9]*.whl 2>/dev/null | head -1 | xargs -r basename | cut -d- -f2; }
wv=$(cut -d- -f2 $p4/warp.name); mv=$(ver mujoco_warp); jv=$(ver mujoco)
[ -n "$mv" ] && [ -n "$jv" ] || { echo "no staged mujoco / mujoco_warp wheel in $p4/wheels" >&2; exit 1; }
python -m venv --system-site-packages "$venv"
# mujoco's core and studio wheels are per Python version: take this machine's from PyPI
"$venv/bin/pip" install -q --no-deps "warp-lang==$wv" "mujoco-warp==$mv" "mujoco==$jv" "mujoco-core==$jv" "mujoco-studio==$jv"
"$venv/bin/python" -c "import warp, mujoco, mujoco_warp; from importlib.metadata import version as v; print('$venv: warp', warp.__version__, 'mujoco', mujoco.__version__, 'mujoco-warp', v('mujoco-warp'))"
