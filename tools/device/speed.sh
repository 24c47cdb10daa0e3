# Issue 7 in one call, within LIMIT s: the throughput table (bench.sh: NWORLD, STEPS, ITERS; the task's
# step compiled, the default on CUDA), then at 8192 worlds the SigLoMa rows with the eager task step
# (task.compile=false), then the profile of one training iteration (benchmarks/profile_iteration.py,
# compiled loss). Up to commit 41bd091 the task step was eager by default and the second table was
# the compiled one (task.compile=true). Back in $OUT:
# bench.json/.txt, bench_tc.json/.txt, profile.json/.txt, log.txt.
here="$(dirname "$0")"
source "$here/common.sh"
LIMIT=${LIMIT:-560}
LIMIT=${BENCH_S:-300} bash "$here/bench.sh" > /dev/null
timeout $(( (LIMIT - $(el)) / 2 )) python -m siglona.bench --nworld 8192 --steps ${STEPS:-50} --iterations ${ITERS:-4} \
  --rows physics siglona_env siglona_tf siglona_collect_compile siglona_ppo_compile --set task.compile=false \
  --json $OUT/bench_tc.json 2>&1 | filt > $OUT/bench_tc.txt
echo "== eager task bench exit $? at $(el)s" >> $L; tail -8 $OUT/bench_tc.txt >> $L
timeout $(( LIMIT - $(el) - 5 )) python benchmarks/profile_iteration.py --num-envs 8192 --compile \
  --json $OUT/profile.json 2>&1 | filt > $OUT/profile.txt
echo "== profile exit $? at $(el)s" >> $L
tail -c 11000 $L
