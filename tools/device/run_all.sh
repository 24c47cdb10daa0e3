# One device call: locomotion training, tracking benchmark, then SigLoMa training with the new
# controller in what time is left. Everything lands in $OUT (log.txt + results).
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-540}
RES=""; [ -n "$RESUME" ] && RES="resume=$RESUME"
python train.py task=locomotion $RES env.num_envs=${LOCO_ENVS:-4096} algo.deadline=$(( T0 + ${LOCO_END:-360} )) algo.print_every=10 hydra.run.dir=/tmp/loco hydra.output_subdir=null logger.backends=[csv] 2>&1 | filt >> $L
echo "== loco done at $(el)s" >> $L
mkdir -p $OUT/loco && cp /tmp/loco/checkpoint.pt /tmp/loco/controller.pt /tmp/loco/metrics.jsonl $OUT/loco/ 2>>$L
timeout 60 python -m siglona.tracking --controller /tmp/loco/controller.pt --episodes 1000 --c-episodes 5 --json $OUT/tracking.json 2>&1 | filt | tail -8 >> $L
echo "== tracking done at $(el)s" >> $L
REM=$(( LIMIT - $(el) - 60 ))
if [ $REM -gt 40 ]; then
  python train.py +experiment=siglona task.controller=/tmp/loco/controller.pt algo.deadline=$(( T0 + LIMIT - 60 )) algo.print_every=10 algo.save_every=25 logger.video_every=0 hydra.run.dir=/tmp/sig hydra.output_subdir=null logger.backends=[csv] 2>&1 | filt >> $L
  mkdir -p $OUT/sig && cp /tmp/sig/checkpoint.pt /tmp/sig/metrics.jsonl $OUT/sig/ 2>>$L
fi
echo "== siglona done at $(el)s" >> $L
timeout 30 python -m pytest -q -p no:warnings -k cuda tests/test_sigma_points.py tests/test_blind_spot.py tests/test_kalman.py tests/test_history.py tests/test_noise.py 2>&1 | tail -4 >> $L
REM=$(( LIMIT - $(el) - 25 ))
[ $REM -gt 20 ] && timeout $REM python -m siglona.bench --nworld 4096 8192 --rows physics loco_env --steps 100 --json $OUT/bench.json 2>&1 | filt | tail -6 >> $L
echo "== all done at $(el)s" >> $L
tail -c 9000 $L
