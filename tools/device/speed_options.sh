# The opt-in speed options against the defaults, at NWORLD (default 8192) worlds, one bench process
# per option set, within LIMIT s. Back in $OUT: options.json (every set's rows, written after each
# set) and options.txt (the table: env-steps/s and the ratio to the defaults of the same call).
# Enc-GRU's backends: ROWS="physics siglona_collect siglona_ppo" SETS="+experiment=enc_gru policy.gru.backend=pad|+experiment=enc_gru"
# (the first set is the baseline of the ratios; name it "defaults" only for the default config).
# A set that begins with @DIR runs the bench of another tree, e.g. an older commit staged by
# tools/device/stage_ref.sh (carried as .ab/<commit>): SETS="defaults|@.ab/41bd091 task.compile=true|defaults"
# times that commit between two runs of this one, on the same machine (the rest of the set, if
# any, are its overrides; "@.ab/41bd091" alone runs its defaults). BENCH_ARGS: more bench arguments
# (--device cpu to try it here).
source "$(dirname "$0")/common.sh"
LIMIT=${LIMIT:-500}
NWORLD=${NWORLD:-8192}
ROWS=${ROWS:-physics siglona_tf siglona_collect_compile siglona_ppo_compile}
SETS=${SETS:-"defaults|$SPEED_OPTS|task.compile_reset=true|task.compile_controller=true|perception.history.compile=true|env.sync_free_reset=true $SPEED_OPTS|task.compile_mode=reduce-overhead"}
IFS='|' read -ra sets <<< "$SETS"
rm -rf /tmp/options && mkdir -p /tmp/options  # a warm machine keeps an earlier call's sets: not theirs to report
for i in "${!sets[@]}"; do
  s=${sets[$i]}
  left=$(( LIMIT - $(el) - 10 ))
  [ $left -gt 30 ] || { echo "== no time left for: $s" >> $L; break; }
  tree=$PWD; rest=$s
  if [ "${s#@}" != "$s" ]; then  # @DIR [overrides]: that tree's bench
    tree=$(cd "$(echo "${s#@}" | cut -d' ' -f1)" && pwd) || { echo "== set $i: no tree ${s%% *}" >> $L; continue; }
    rest=$(echo "$s" | cut -s -d' ' -f2-)
    echo "== set $i runs the tree $tree ($(cat $tree/COMMIT 2>/dev/null || echo 'no COMMIT file'))" >> $L
  fi
  over=""; [ "$rest" = defaults ] || [ -z "$rest" ] || over="--set $rest"
  ( cd "$tree" && PYTHONPATH=/tmp/site:$tree timeout $left python -m siglona.bench --nworld $NWORLD --rows $ROWS \
    --steps ${STEPS:-30} --iterations ${ITERS:-3} ${BENCH_ARGS:-} $over --json /tmp/options/$i.json ) 2>&1 | filt > /tmp/options/$i.txt
  echo "== set $i ($s) exit $? at $(el)s" >> $L
  python - "$OUT" "$NWORLD" "${sets[@]:0:$((i + 1))}" <<'PY' >> $L 2>&1
import json, sys
from pathlib import Path
out, n, sets = Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
res = {}
for i, s in enumerate(sets):  # a set named twice (a baseline run again, for drift) keeps both rows
    p = Path(f"/tmp/options/{i}.json")
    res[s if sets.count(s) == 1 else f"{s} (set {i})"] = json.loads(p.read_text())["results"].get(n, {}) if p.is_file() else {}
(out / "options.json").write_text(json.dumps(res, indent=2))
base = next(iter(res.values()), {})  # the first set is the baseline
rows = [k for k in base if not k.endswith("_gb") and isinstance(base[k], float)]
lines = [f"{n} worlds, env-steps/s (ratio to the first set, {sets[0]}, of this call)", "| options | " + " | ".join(rows) + " |",
         "|---|" + "---|" * len(rows)]
for s, r in res.items():
    cells = [f"{r[k]:.3g} ({r[k] / base[k]:.2f}x)" if k in r and base.get(k) else "-" for k in rows]
    lines.append(f"| {s} | " + " | ".join(cells) + " |")
(out / "options.txt").write_text("\n".join(lines) + "\n")
print(lines[-1])
PY
done
cat $OUT/options.txt >> $L 2>/dev/null
tail -c 11000 $L
