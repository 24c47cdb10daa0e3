# SigLoMa training to a deadline (LIMIT s for the whole call), then the throughput table
# (BENCH_S=0: none; BENCH_JSON=1: also as JSON). CONTROLLER: the low-level controller (default: the shipped one);
# RESUME: a checkpoint to continue (e.g. /tmp/sig/checkpoint.pt on the same warm machine).
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-570}
CONTROLLER=${CONTROLLER:-default}
BENCH_S=${BENCH_S:-100}
# TCN_BENCH=1: first time both TCN computations here and train with the faster (policy.tcn.impl)
if [ -n "${TCN_BENCH:-}" ]; then
  timeout 90 python benchmarks/tcn_impl.py --no-compile --json $OUT/tcn_impl.json 2>&1 | tail -14 >> $L
  impl=$(python -c "import json; print(json.load(open('$OUT/tcn_impl.json'))['fastest_eager'].split(', ')[1])") \
    && SIG_ARGS="${SIG_ARGS:-} policy.tcn.impl=$impl" && echo "== training with policy.tcn.impl=$impl" >> $L
fi
python train.py +experiment=siglona task.controller=$CONTROLLER ${RESUME:+resume=$RESUME} ${SIG_ARGS:-} \
  algo.deadline=$(( T0 + LIMIT - BENCH_S - 20 )) algo.log_every=10 algo.save_every=25 logger.video_every=0 \
  hydra.run.dir=/tmp/sig hydra.output_subdir=null logger.backends=[csv] 2>&1 | filt > $OUT/sig_train.txt
echo "== siglona exit $? at $(el)s" >> $L
tail -30 $OUT/sig_train.txt >> $L
mkdir -p $OUT/sig && cp /tmp/sig/checkpoint.pt /tmp/sig/metrics.jsonl $OUT/sig/ 2>>$L
[ "$BENCH_S" -gt 0 ] && timeout $(( LIMIT - $(el) - 5 )) python -m siglona.bench --nworld 4096 \
  --rows physics loco_env siglona_env siglona_tf --steps 50 --controller $CONTROLLER \
  ${BENCH_JSON:+--json $OUT/bench.json} 2>&1 | filt | tail -12 >> $L
echo "== all done at $(el)s" >> $L
tail -c 11000 $L
