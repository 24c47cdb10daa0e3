# Plan item 2 in one call after p1-p3: install, the CUDA graph's replay-equals-eager test, where
# graphed and side-stream batches part from eager ones (graph_diag.py streams, DIAG_S s; default 0:
# it showed in the thirty-seventh session that every sim entry point runs on torch's stream), the
# speed of the defaults and of every opt-in option with the graphed rollout at NWORLD (8192) worlds
# (LIMIT: seconds for those sets, from their start), then the profile of an iteration with the graph
# (PROFILE_S s; the compiled update's first minibatches take most of it). Back in $OUT:
# install.txt, graph_test.txt, diag.txt, options.txt/json, options/*.txt, profile.txt, log.txt; with
# TRAIN_S > 0 also a training run of that many seconds at the end (SIG_ARGS, tools/device/siglona.sh:
# sig_train.txt, sig/metrics.jsonl and sig/checkpoint.pt).
# SIGLONA_COMMIT=<hash> bash tools/device/graph_call.sh   (carry .gpu/p4 .menagerie .objects)
[ -n "$SKIP_INSTALL" ] || bash .gpu/p4/install.sh > $OUT/install.txt 2>&1 || { tail -5 $OUT/install.txt; exit 1; }
source "$(dirname "$0")/common.sh"
if [ "${TEST_S:-200}" -gt 0 ]; then  # TEST_S=0 skips it (timeout 0 would mean no limit)
  timeout ${TEST_S:-200} python -m pytest -q -s -p no:cacheprovider tests/test_graphed.py tests/test_update_graph.py -k replays 2>&1 \
    | filt > /tmp/graph_test.txt
  rc=${PIPESTATUS[0]}
  tail -60 /tmp/graph_test.txt > $OUT/graph_test.txt  # and every test's error lines (the tail has the last one's only)
  grep "^E  \|^FAILED\|^tests/.*Error\|passed\|failed\|largest differences" /tmp/graph_test.txt | cut -c1-700 > $OUT/graph_errors.txt
  echo "== graph test exit $rc at $(el)s" >> $L
  tail -3 $OUT/graph_test.txt >> $L
  timeout 60 python -m pytest -q -s -p no:cacheprovider tests/test_masked_reset.py -k cuda 2>&1 | filt | tail -20 > $OUT/masked_test.txt
  echo "== masked-reset kernels' CUDA test exit $? at $(el)s" >> $L; tail -2 $OUT/masked_test.txt >> $L
fi
if [ "${DIAG_S:-0}" -gt 0 ]; then
  timeout ${DIAG_S} python tools/device/graph_diag.py 64 streams 2>&1 | filt | grep -v "^Warp\|^   " > $OUT/diag.txt
  echo "== diag exit $? at $(el)s" >> $L
fi
NWORLD=${NWORLD:-8192}; export NWORLD  # the profile below runs at it too
EVERY="$SPEED_OPTS env.sync_free_reset=true algo.cudagraph_rollout=true"  # SETS may name it: "EVERY|EVERY algo.cudagraph_update=true"
[ -z "$SETS" ] || SETS=${SETS//EVERY/$EVERY}
ROWS=${ROWS:-"physics siglona_collect_compile siglona_ppo_compile"} ITERS=${ITERS:-5} \
  SETS=${SETS:-"defaults|$EVERY"} \
  LIMIT=${LIMIT:-290} bash "$(dirname "$0")/speed_options.sh" > /dev/null
# each set's bench output (a failed capture's warning names its first error) comes back too
mkdir -p $OUT/options && for f in /tmp/options/*.txt; do [ -f "$f" ] && tail -c 20000 "$f" > $OUT/options/$(basename "$f"); done
grep -hs "cudagraph_rollout\|cudagraph_update\|Warning" /tmp/options/*.txt | sort | uniq -c | head -20 >> $L
if [ "${PROFILE_S:-190}" -gt 0 ]; then
  timeout ${PROFILE_S:-190} python benchmarks/profile_iteration.py --num-envs $NWORLD --compile --top 30 --json $OUT/profile.json \
    --set $EVERY ${PROFILE_SET:-} 2>&1 | filt \
    | grep -v '^Warp\|^   [A-Z]\|^     ["/]' > $OUT/profile.txt  # not Warp's banner (the top ops' lines are indented too)
  echo "== profile exit $? at $(el)s" >> $L
fi
if [ "${TRAIN_S:-0}" -gt 0 ]; then  # then TRAIN_S s of SigLoMa training (SIG_ARGS; siglona.sh, which installs nothing)
  LIMIT=$TRAIN_S BENCH_S=0 bash "$(dirname "$0")/siglona.sh" > /dev/null
fi
tail -c 6000 $L
