# Table 1 on the GPU for CKPT (default /tmp/sig/checkpoint.pt) in each perception mode of MODES
# (default "sim50 kf5hz raw5hz"), RUNS x TRIALS per object, within LIMIT seconds; EVAL_ARGS: more overrides.
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-540}
CKPT=${CKPT:-/tmp/sig/checkpoint.pt}
for mode in ${MODES:-sim50 kf5hz raw5hz}; do
  REM=$(( LIMIT - $(el) - 5 )); [ $REM -lt 30 ] && break
  timeout $REM python evaluate.py "eval.checkpoints=[$CKPT]" eval.controller=${CONTROLLER:-default} \
    eval.runs=${RUNS:-3} eval.trials=${TRIALS:-100} eval.wandb_table=false perception=$mode \
    hydra.run.dir=/tmp/eval_$mode logger.backends=[csv] ${EVAL_ARGS:-} 2>&1 | filt | tail -14 >> $L
  mkdir -p $OUT/eval && cp /tmp/eval_$mode/results.json $OUT/eval/results_$mode.json 2>>$L
  echo "== eval $mode done at $(el)s" >> $L
done
tail -c 11000 $L
