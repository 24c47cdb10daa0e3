# One call: SigLoMa training (siglona.sh, SIG_S seconds, no bench) then table 1 of its checkpoint
# in the perception modes of MODES (evaluate.sh, the rest of LIMIT). Eight files at most come
# back: log.txt, install.txt, sig_train.txt, tcn_impl.json, sig/{checkpoint.pt,metrics.jsonl} and
# one eval/results_<mode>.json per mode (so two modes when the others are there).
here="$(dirname "$0")"
source "$here/common.sh"
LIMIT=${LIMIT:-560}
LIMIT=${SIG_S:-380} BENCH_S=0 bash "$here/siglona.sh" > /dev/null
LIMIT=$(( LIMIT - $(el) )) MODES=${MODES:-sim50 kf5hz} bash "$here/evaluate.sh" > /dev/null
tail -c 11000 "$L"
