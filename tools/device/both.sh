# One call for both: locomotion (loco.sh, LOCO_S seconds) then SigLoMa (siglona.sh, SIG_S seconds).
# Eight files come back: log.txt, loco_train.txt, loco/{controller.pt,metrics.jsonl},
# tracking.json, sig_train.txt, sig/{checkpoint.pt,metrics.jsonl}.
here="$(dirname "$0")"
LIMIT=${LOCO_S:-330} bash "$here/loco.sh" > /dev/null
[ -f /tmp/loco/controller.pt ] && CONTROLLER=/tmp/loco/controller.pt LIMIT=${SIG_S:-240} BENCH_S=${BENCH_S:-60} bash "$here/siglona.sh" > /dev/null
tail -c 11000 "$OUT/log.txt"
