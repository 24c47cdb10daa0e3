# Device call 1 (fresh machine, after the staged install): locomotion-controller training to a
# deadline; meanwhile a short SigLoMa smoke run and the CUDA transform tests (they share the
# kernel compile); then the tracking benchmark. Results land in $OUT as they come.
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-570}
SMOKE_CTRL=${SMOKE_CTRL:-.devrun/untrained_controller.pt}
python train.py task=locomotion env.num_envs=${LOCO_ENVS:-4096} algo.deadline=$(( T0 + LIMIT - 75 )) \
  algo.log_every=10 algo.save_every=50 hydra.run.dir=/tmp/loco hydra.output_subdir=null \
  logger.backends=[csv] > $OUT/loco_train.txt 2>&1 &
LOCO=$!
{ python train.py +experiment=siglona task.controller=$SMOKE_CTRL env.num_envs=256 algo.max_iterations=3 \
    algo.log_every=1 logger.video_every=0 hydra.run.dir=/tmp/smoke hydra.output_subdir=null \
    logger.backends=[csv] 2>&1 | filt | tail -25
  echo "== smoke done at $(el)s"
  timeout 60 python -m pytest -q -p no:warnings -k cuda tests/test_sigma_points.py tests/test_blind_spot.py \
    tests/test_kalman.py tests/test_history.py tests/test_noise.py 2>&1 | tail -4; } >> $L 2>&1
wait $LOCO; echo "== loco exit $? at $(el)s" >> $L
filt < $OUT/loco_train.txt | tail -40 >> $L
echo "warp modules: $(grep -c '(compiled)' $OUT/loco_train.txt) compiled, $(grep -c '(cached)' $OUT/loco_train.txt) from the cache" >> $L
mkdir -p $OUT/loco && cp /tmp/loco/controller.pt /tmp/loco/metrics.jsonl $OUT/loco/ 2>>$L
timeout $(( LIMIT - $(el) - 5 )) python -m siglona.tracking --controller /tmp/loco/controller.pt --episodes 1000 \
  --c-episodes 5 --json $OUT/tracking.json 2>&1 | filt | tail -10 >> $L
echo "== all done at $(el)s" >> $L
tail -c 11000 $L
