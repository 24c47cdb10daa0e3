# The throughput table of issue 7 (python -m siglona.bench) for NWORLD (default 1024 4096 8192 16384)
# and ROWS (default: all; COMPILE_AT: sizes of the *_ppo_compile rows), within LIMIT seconds; JSON after every size into $OUT/bench.json.
# BENCH_ARGS: more arguments, e.g. BENCH_ARGS="--set +speed=graphs" (SigLoMa rows only: the preset's keys are the SigLoMa task's).
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-300}
timeout $(( LIMIT - $(el) - 5 )) python -m siglona.bench --nworld ${NWORLD:-1024 4096 8192 16384} \
  ${ROWS:+--rows $ROWS} ${COMPILE_AT:+--compile-at $COMPILE_AT} --steps ${STEPS:-50} --iterations ${ITERS:-4} --controller ${CONTROLLER:-default} \
  ${BENCH_ARGS:-} --json $OUT/bench.json 2>&1 | filt > $OUT/bench.txt
echo "== bench exit $? at $(el)s" >> $L
tail -20 $OUT/bench.txt >> $L
