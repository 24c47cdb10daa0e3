# A short device call: locomotion training to a deadline, tracking, CUDA transform tests, bench.
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-430}
python train.py task=locomotion env.num_envs=4096 algo.deadline=$(( T0 + LIMIT - 130 )) algo.print_every=10 hydra.run.dir=/tmp/loco hydra.output_subdir=null logger.backends=[csv] 2>&1 | filt >> $L
echo "== loco done at $(el)s" >> $L
mkdir -p $OUT/loco && cp /tmp/loco/checkpoint.pt /tmp/loco/controller.pt /tmp/loco/metrics.jsonl $OUT/loco/ 2>>$L
timeout 40 python -m siglona.tracking --controller /tmp/loco/controller.pt --episodes 1000 --c-episodes 3 --seconds 8 --json $OUT/tracking.json 2>&1 | filt | tail -8 >> $L
echo "== tracking done at $(el)s" >> $L
timeout 25 python -m pytest -q -p no:warnings -k cuda tests/test_sigma_points.py tests/test_blind_spot.py tests/test_kalman.py tests/test_history.py tests/test_noise.py 2>&1 | tail -3 >> $L
REM=$(( LIMIT - $(el) ))
[ $REM -gt 15 ] && timeout $REM python -m siglona.bench --nworld 4096 --rows physics loco_env siglona_env siglona_tf --steps 50 --controller /tmp/loco/controller.pt --json $OUT/bench.json 2>&1 | filt | tail -8 >> $L
echo "== all done at $(el)s" >> $L
tail -c 9000 $L
