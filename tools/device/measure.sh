# After a training call on the same warm machine: the throughput table (bench.sh, BENCH_LIMIT s),
# the profile of one SigLoMa iteration at PROF_ENVS worlds (PROF_LIMIT s), then table 1 for CKPT
# in the perception modes (evaluate.sh, the rest of LIMIT).
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-560}
LIMIT=${BENCH_LIMIT:-240} bash "$(dirname "$0")/bench.sh" > /dev/null
REM=$(( ${PROF_LIMIT:-90} )); [ $(( LIMIT - $(el) - REM )) -lt 60 ] && REM=0
[ $REM -gt 0 ] && timeout $REM python benchmarks/profile_iteration.py --num-envs ${PROF_ENVS:-16384} \
  ${PROF_COMPILE:+--compile} --json $OUT/profile.json 2>&1 | filt > $OUT/profile.txt
echo "== profile exit $? at $(el)s" >> $L
LIMIT=$(( LIMIT - $(el) )) bash "$(dirname "$0")/evaluate.sh" > /dev/null
tail -c 11000 $L
