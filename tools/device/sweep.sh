# Table 1's ablation sweep on one GPU: the experiments of EXPS (default the six of table 1) trained
# side by side, one process each, NENV worlds and at most ITERS iterations each, all stopped by
# one deadline (LIMIT s for the whole call). Back in $OUT:
# log.txt, metrics.jsonl (every run's log lines, tagged "experiment"), checkpoints_{a,b}.tar (each run's
# checkpoint without optimiser and replay store, <experiment>.pt, as tools/ship_policy.py writes it).
# Equal budgets: every run keeps checkpoint_it<N>.pt each KEEP iterations; the packed checkpoints
# are those of the largest N that every run reached (the same env steps for every row), listed
# comma-separated in /tmp/sweep/equal.txt for the next call on the same machine:
# CKPT=$(cat /tmp/sweep/equal.txt) MODES=sim50 bash tools/device/evaluate.sh
# SWEEP_ARGS: overrides for every run (device=cpu to try it here); SEED: the runs' seed. On a machine of
# several GPUs the runs take them in turn (NGPU, default: all the machine has). CUDA_TESTS=1 (default)
# runs the CUDA-only transform tests beside the training, into log.txt.
# Continuing a sweep: RESUME_FROM=<dir> resumes each run from <dir>/<experiment>.pt where that
# exists (full checkpoints: optimiser, curriculum). Every call leaves the full checkpoints of the
# equal-budget iteration in /tmp/sweep_resume (RESUME_FROM=/tmp/sweep_resume for the next call on the
# same machine); with FULL=1 they come back too, as full_a.tar, full_b.tar, ... (under 15 MiB
# each) in place of the stripped checkpoints (tools/ship_policy.py strips them here). Unpacked into
# an ignored folder (.sweep/), carried, and named in RESUME_FROM, they continue the sweep in a later
# session. PACK=latest packs each run's latest kept full checkpoint instead (left in /tmp/sweep_latest
# too: RESUME_FROM=/tmp/sweep_latest continues every run where it stopped), for rows that started at
# different iterations and catch up over several calls (ITERS the common target).
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-570}
EXPS=${EXPS:-siglona enc_mlp enc_gru no_tcn no_asc no_hint}
NENV=${NENV:-4096}
ITERS=${ITERS:-100000}
KEEP=${KEEP:-50}
SEED=${SEED:-0}
DEADLINE=$(( T0 + LIMIT - ${PACK_S:-40} ))
mkdir -p /tmp/sweep
echo "== sweep of $EXPS: $NENV worlds, at most $ITERS iterations each, deadline in $(( DEADLINE - $(date +%s) )) s" >> $L
pids=""
# on a machine of several GPUs the runs take them in turn (NGPU: how many; default all it has)
NGPU=${NGPU:-$(nvidia-smi -L 2>/dev/null | grep -c '^GPU' || true)}
[ "${NGPU:-0}" -ge 1 ] 2>/dev/null || NGPU=1
i=0
for e in $EXPS; do
  res=""
  if [ -n "${RESUME_FROM:-}" ] && [ -f "$RESUME_FROM/$e.pt" ]; then
    cp "$RESUME_FROM/$e.pt" /tmp/sweep/$e.resume.pt  # the run dir's own files may replace the source
    res="resume=/tmp/sweep/$e.resume.pt"
  fi
  # a run dir of an earlier call on this machine moves aside: the equal-budget iteration below
  # must see only this call's kept checkpoints
  [ -d /tmp/sweep/$e ] && mkdir -p /tmp/sweep_old && mv /tmp/sweep/$e /tmp/sweep_old/$e.$T0
  gpu=$(( i % NGPU )); i=$(( i + 1 ))
  echo "== $e: ${res:-from scratch}, GPU $gpu of $NGPU" >> $L
  # inductor's compile workers: a few per run, not one per core for each of seven runs at once
  CUDA_VISIBLE_DEVICES=$gpu OMP_NUM_THREADS=${THREADS:-2} TORCHINDUCTOR_COMPILE_THREADS=${COMPILE_THREADS:-2} python train.py +experiment=$e seed=$SEED env.num_envs=$NENV \
    algo.max_iterations=$ITERS algo.deadline=$DEADLINE algo.log_every=10 algo.save_every=25 algo.keep_every=$KEEP \
    logger.video_every=0 hydra.run.dir=/tmp/sweep/$e hydra.output_subdir=null logger.backends=[csv] \
    $res ${SWEEP_ARGS:-} 2>&1 | filt > /tmp/sweep/$e.txt &
  pids="$pids $!"
done
# beside the training: the CUDA-only tests of the transforms (no host syncs, CUDA equals CPU)
[ "${CUDA_TESTS:-1}" = 1 ] && { timeout 120 python -m pytest -q -p no:warnings -k cuda tests/test_sigma_points.py \
  tests/test_blind_spot.py tests/test_kalman.py tests/test_history.py tests/test_noise.py 2>&1 | tail -4 \
  | sed 's/^/cuda tests: /' >> $L; } &
for p in $pids; do wait $p; done
echo "== training done at $(el)s" >> $L
rm -rf /tmp/sweep_pack && mkdir -p /tmp/sweep_pack  # only this call's checkpoints
# the largest kept iteration that every run reached
N=$(for e in $EXPS; do ls /tmp/sweep/$e/ | sed -n 's/^checkpoint_it0*\([0-9][0-9]*\)\.pt$/\1/p' | sort -n | tail -1; done \
    | sort -n | head -1)
for e in $EXPS; do  # a run that kept nothing (it failed, or ran under KEEP iterations) is left out
  ls /tmp/sweep/$e/checkpoint_it*.pt > /dev/null 2>&1 || echo "== $e kept no checkpoint: left out of the table" >> $L
done
echo "== equal budget: iteration ${N:-none} (kept every $KEEP) is the last that every run with kept checkpoints reached" >> $L
: > /tmp/sweep/equal.txt
rm -rf /tmp/sweep_resume /tmp/sweep_latest && mkdir -p /tmp/sweep_resume /tmp/sweep_latest
for e in $EXPS; do  # each run's latest kept checkpoint too (what PACK=latest packs, and continues)
  last=$(ls /tmp/sweep/$e/checkpoint_it*.pt 2> /dev/null | sort | tail -1)
  [ -n "$last" ] && cp "$last" /tmp/sweep_latest/$e.pt && echo "== $e: latest kept $(basename $last)" >> $L
done
for e in $EXPS; do
  { echo "-- $e"; tail -3 /tmp/sweep/$e.txt; } >> $L
  c=/tmp/sweep/$e/checkpoint_it$(printf %06d ${N:-0}).pt
  if [ ! -f $c ]; then  # e.g. a run resumed past N beside one from scratch
    ls /tmp/sweep/$e/checkpoint_it*.pt > /dev/null 2>&1 && echo "== $e has no checkpoint at iteration $N: left out" >> $L
    continue
  fi
  cp $c /tmp/sweep_resume/$e.pt
  [ "${FULL:-0}" = 1 ] || python tools/ship_policy.py $c --out /tmp/sweep_pack/$e.pt \
    --note "sweep: $e, iteration $N, $NENV worlds, seed $SEED, commit ${SIGLONA_COMMIT:-?}" >> $L 2>&1
  echo -n "${c}," >> /tmp/sweep/equal.txt
done
sed -i 's/,$//' /tmp/sweep/equal.txt
# tars under the 16 MiB a returned file may have: the stripped checkpoints (about 2.2 MiB each) as
# checkpoints_a.tar, ..., or with FULL=1 the full ones (about 7 MiB each) as full_a.tar, ...
if [ "${FULL:-0}" = 1 ]; then src=/tmp/sweep_resume; pre=full; else src=/tmp/sweep_pack; pre=checkpoints; fi
[ "${PACK:-equal}" = latest ] && { src=/tmp/sweep_latest; pre=full; }  # full, each run's latest
python tools/device/pack.py "$src" "$OUT" "$pre" >> $L 2>&1
# TAIL=<n>: each run's last n kept checkpoints too, stripped (<experiment>_it<N>.pt, about 2.2 MiB
# each), as tail_a.tar, ...: one checkpoint's success swings between kept iterations (README), so
# a row is the mean of its last few. Give it PACK_S (about 2 s a checkpoint on top of the 40).
if [ "${TAIL:-0}" -gt 0 ]; then
  rm -rf /tmp/sweep_tail && mkdir -p /tmp/sweep_tail
  for e in $EXPS; do
    cs=$(ls /tmp/sweep/$e/checkpoint_it*.pt 2> /dev/null | sort | tail -$TAIL)
    [ -n "$cs" ] && python tools/ship_policy.py $cs --out-dir /tmp/sweep_tail --prefix $e \
      --note "sweep: $e, $NENV worlds, seed $SEED, commit ${SIGLONA_COMMIT:-?}" >> $L 2>&1
  done
  python tools/device/pack.py /tmp/sweep_tail "$OUT" tail >> $L 2>&1
fi
python - "$OUT/metrics.jsonl" $EXPS <<'EOF' 2>> $L
import json, sys
from pathlib import Path
with open(sys.argv[1], "w") as out:
    for e in sys.argv[2:]:
        p = Path("/tmp/sweep") / e / "metrics.jsonl"
        for line in (p.read_text().splitlines() if p.is_file() else []):
            out.write(json.dumps({"experiment": e, **json.loads(line)}) + "\n")
EOF
echo "== all done at $(el)s" >> $L
tail -c 11000 $L
