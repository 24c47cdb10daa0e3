#!/usr/bin/env bash
# Step 0 of a session with device time, on this CPU machine, in one command (each part is skipped
# when its result is already there): the GPU wheels in .gpu/p1..p4 (../shared/gpu/stage-wheels.sh,
# then stage_extra.sh), the Go2 model and the scanned objects (.menagerie, .objects), Warp's CUDA
# kernel cache built with the staged warp-lang / mujoco-warp (aot_env.sh, aot_cache.py) into
# .gpu/p1/warpcache.tar.xz, and the older trees of REFS (default 41bd091) for speed_options.sh's
# "@.ab/<commit>" sets. 151 s from a new clone (twentieth session).
#   bash tools/device/prepare.sh
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
t0=$(date +%s)
if [ ! -f .gpu/p4/install.sh ]; then bash ../shared/gpu/stage-wheels.sh; fi
ls .gpu/p*/wheels/mujoco_menagerie-*.whl > /dev/null 2>&1 || bash tools/device/stage_extra.sh
[ -d .menagerie ] || cp -r ../shared/menagerie .menagerie
[ -d .objects ] || cp -r ../shared/objects .objects
if [ ! -f .gpu/p1/warpcache.tar.xz ]; then
  [ -x /tmp/aotenv/bin/python ] || bash tools/device/aot_env.sh /tmp/aotenv
  MENAGERIE_ROOT=$PWD/.menagerie SIGLONA_OBJECTS=$PWD/.objects PYTHONPATH=$PWD WANDB_MODE=disabled \
    /tmp/aotenv/bin/python tools/device/aot_cache.py --out .gpu/aot/warpcache.tar.xz
  cp .gpu/aot/warpcache.tar.xz .gpu/p1/
fi
for ref in ${REFS-41bd091}; do [ -f ".ab/$ref/COMMIT" ] || bash tools/device/stage_ref.sh "$ref"; done
du -sh .gpu/p1 .gpu/p2 .gpu/p3 .gpu/p4 .menagerie .objects .ab/* 2>/dev/null
echo "prepared in $(( $(date +%s) - t0 )) s; the calls: tools/device/README.md"
