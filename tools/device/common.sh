# Shared setup of the device scripts (sourced): environment, timer, log, output filter.
set -o pipefail
export PYTHONPATH=/tmp/site:$PWD MENAGERIE_ROOT=$PWD/.menagerie SIGLONA_OBJECTS=$PWD/.objects \
  WARP_CACHE_PATH=/tmp/warpcache PYTHONUNBUFFERED=1 WANDB_MODE=disabled MUJOCO_GL=disable
T0=${T0:-$(date +%s)}  # a script may start its clock before the install
# every opt-in speed option of the task and the perception transforms (speed_options.sh, graph_call.sh, quick_call.sh)
SPEED_OPTS="task.compile_reset=true task.compile_controller=true perception.noise.compile=true perception.blind_spot.compile=true perception.history.compile=true"
[ -n "$SIGLONA_COMMIT" ] || echo "SIGLONA_COMMIT is not set: run files will name the git metadata of the copied tree" >> $OUT/log.txt
L=$OUT/log.txt
el() { echo $(( $(date +%s) - T0 )); }
filt() { grep --line-buffered -v "^Module .* load on device\|took .*ms"; }
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  python -c "import torch, warp, mujoco_warp, torchrl; print('torch', torch.__version__, 'torchrl', torchrl.__version__, 'warp', warp.__version__)"
  # the host: a launch-bound step runs at the speed of one host core, so name it and its load
  echo "host: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"; } >> $L 2>&1
