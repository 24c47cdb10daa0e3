# After sweep.sh, on the same warm machine: table 1 of the equal-budget checkpoints it listed in
# /tmp/sweep/equal.txt, in sim50 for every run but no_bs_noise (table 1's six rows), then kf5hz for the SigLoMa and No BS-Noise runs
# (the paper's real-world comparison), then raw5hz (No KF) for SigLoMa, as far as LIMIT allows.
here="$(dirname "$0")"
source "$here/common.sh"
LIMIT=${LIMIT:-300}
pick() { tr , '\n' < /tmp/sweep/equal.txt | grep -E "/($1)/" | paste -sd,; }
ALL=$(tr , '\n' < /tmp/sweep/equal.txt | grep -v /no_bs_noise/ | paste -sd,)
echo "== sweep_eval: $ALL" >> $L
LIMIT=$(( LIMIT - $(el) )) CKPT=$ALL MODES=sim50 bash "$here/evaluate.sh" > /dev/null
KF=$(pick "siglona|no_bs_noise")
[ -n "$KF" ] && LIMIT=$(( LIMIT - $(el) )) CKPT=$KF MODES=kf5hz bash "$here/evaluate.sh" > /dev/null
RAW=$(pick siglona)
[ -n "$RAW" ] && LIMIT=$(( LIMIT - $(el) )) CKPT=$RAW MODES=raw5hz bash "$here/evaluate.sh" > /dev/null
echo "== sweep_eval done at $(el)s" >> $L
tail -c 11000 $L
