# Plan item 2 in one call after p1-p3: install, the CUDA graph's replay-equals-eager test, where
# graphed and side-stream batches part from eager ones (graph_diag.py streams, DIAG_S s; 0 skips),
# then the speed of the defaults, of every opt-in option with the graphed rollout, and of the TCN's
# `last` form, at NWORLD (8192) worlds. Back in $OUT: install.txt, graph_test.txt, diag.txt,
# options.txt/json, log.txt.
# SIGLONA_COMMIT=<hash> bash tools/device/graph_call.sh   (carry .gpu/p4 .menagerie .objects)
[ -n "$SKIP_INSTALL" ] || bash .gpu/p4/install.sh > $OUT/install.txt 2>&1 || { tail -5 $OUT/install.txt; exit 1; }
source "$(dirname "$0")/common.sh"
timeout ${TEST_S:-200} python -m pytest -x -q -s -p no:cacheprovider tests/test_graphed.py -k replays 2>&1 \
  | filt | tail -60 > $OUT/graph_test.txt
echo "== graph test exit $? at $(el)s" >> $L
tail -3 $OUT/graph_test.txt >> $L
if [ "${DIAG_S:-150}" -gt 0 ]; then
  timeout ${DIAG_S:-150} python tools/device/graph_diag.py 64 streams 2>&1 | filt | grep -v "^Warp\|^   " > $OUT/diag.txt
  echo "== diag exit $? at $(el)s" >> $L
fi
NWORLD=${NWORLD:-8192} ROWS=${ROWS:-"physics siglona_collect_compile siglona_ppo_compile"} ITERS=${ITERS:-5} \
  SETS=${SETS:-"defaults|$SPEED_OPTS env.sync_free_reset=true algo.cudagraph_rollout=true|policy.tcn.impl=last"} \
  LIMIT=${LIMIT:-470} bash "$(dirname "$0")/speed_options.sh"
# each set's bench output (a failed capture's warning names its first error) comes back too
mkdir -p $OUT/options && for f in /tmp/options/*.txt; do tail -c 20000 "$f" > $OUT/options/$(basename "$f"); done
grep -h "cudagraph_rollout\|Warning" /tmp/options/*.txt | sort | uniq -c | head -20 >> $L
