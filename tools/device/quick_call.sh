# The shortest device call (plan item 5, for a start that leaves under about 300 s): install, then one
# bench process at NWORLD (8192) worlds with the overrides SET (default: every opt-in option, the
# sync-free reset, the graphed rollout and the TCN's `last` form), its output streamed into
# $OUT/bench.txt as it comes, so that a call cut by its timeout still returns the physics rate and
# each iteration's rates measured so far. No replay-equals-eager test (graph_call.sh has it).
# SIGLONA_COMMIT=<hash> LIMIT=<s> bash tools/device/quick_call.sh   (carry .gpu/p4 .menagerie .objects)
T0=$(date +%s)  # LIMIT counts the install too
[ -n "$SKIP_INSTALL" ] || bash .gpu/p4/install.sh > $OUT/install.txt 2>&1 || { tail -5 $OUT/install.txt; exit 1; }
source "$(dirname "$0")/common.sh"
echo "== installed at $(el)s" >> $L
SET=${SET:-"$SPEED_OPTS env.sync_free_reset=true algo.cudagraph_rollout=true policy.tcn.impl=last"}
timeout $(( ${LIMIT:-200} - $(el) )) python -m siglona.bench --nworld ${NWORLD:-8192} \
  --rows ${ROWS:-physics siglona_collect_compile siglona_ppo_compile} --steps ${STEPS:-30} \
  --iterations ${ITERS:-4} ${BENCH_ARGS:-} --set $SET --json $OUT/bench.json 2>&1 | filt > $OUT/bench.txt
echo "== bench exit $? at $(el)s" >> $L
grep -h "Warning\|worlds, \|^\[it " $OUT/bench.txt | tail -20 >> $L
tail -c 6000 $L
