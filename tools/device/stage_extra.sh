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
# Fails naming those of pyproject.toml's dependencies that neither the staged wheels nor the GPU image (torch, numpy,
# absl-py, etils, cloudpickle; see ../shared/gpu/README.md) provide. wandb, matplotlib and moviepy
# are imported only when a run asks for them (logger.backends=[wandb], the table's PNG, videos).
python3 - "$root" <<'PY'
import sys, tomllib
from pathlib import Path
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name, parse_wheel_filename
root = Path(sys.argv[1])
deps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
names = {canonicalize_name(Requirement(d).name) for d in deps}
wheels = [w.name for w in root.glob(".gpu/p*/wheels/*.whl")]
wheels += [n.read_text().strip() for n in root.glob(".gpu/p*/warp.name")]  # warp, in pieces
staged = {parse_wheel_filename(w)[0] for w in wheels}
image = {"torch", "numpy", "absl-py", "etils", "cloudpickle"}
lazy = {"wandb", "matplotlib", "moviepy"}
missing = sorted(names - staged - image - lazy)
if missing:
    sys.exit(f"NOT staged and not in the GPU image: {', '.join(missing)}")
print("every required dependency is staged or in the image")
PY
