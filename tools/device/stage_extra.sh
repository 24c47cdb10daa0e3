#!/usr/bin/env bash
# After ../shared/gpu/stage-wheels.sh: the pure-Python wheels that siglona needs on the GPU machine
# and that script does not stage (mujoco-menagerie: robot.py loads the Go2 through it, reading
# MENAGERIE_ROOT; tqdm: evaluate.py's progress bar), into the last piece's wheels/, which
# install.sh installs with the rest.
set -euo pipefail
root=$(git rev-parse --show-toplevel)
last=$(ls -d "$root"/.gpu/p*/wheels 2> /dev/null | sort -V | tail -1)
[ -n "$last" ] || { echo "no .gpu/p*/wheels: run bash ../shared/gpu/stage-wheels.sh first" >&2; exit 1; }
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform any -d "$last" "mujoco-menagerie>=2026.10" tqdm
ls "$last" | grep -i "menagerie\|tqdm"
