#!/usr/bin/env bash
# One benchmark run: "name<TAB>command". Prints one line when it ends: which, how long, score.
# Used by benchmark.sh (local workers) and benchmark/slurm.sbatch (one array task each).
line=$1
name=${line%%$'\t'*}
cmd=${line#*$'\t'}
logs="${OFFRL_RUN_DIR:-runs}/logs"
mkdir -p "$logs"
rm -f "$logs/$name.failed"  # a run that is still going is neither done nor failed
start=$(date +%s)
# appended: a resumed run (every run gets --resume) keeps the log of its earlier sittings
echo "== $(date -u '+%Y-%m-%d %H:%M:%S UTC') $cmd" >> "$logs/$name.log"
OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 bash -c "$cmd" >> "$logs/$name.log" 2>&1
rc=$?
secs=$(( $(date +%s) - start ))
if [ $rc -eq 0 ]; then
  score=$(tail -n 1 "$logs/$name.log" | python -c "import json,sys; d=json.load(sys.stdin); s=d['final_normalized_score']; print('n/a' if s is None else f'{s:.1f}')" 2>/dev/null || echo "?")
  echo "done   $name  ${secs}s  normalized score $score"
else
  echo "$rc" > "$logs/$name.failed"
  echo "FAILED $name  ${secs}s  exit $rc  (log: $logs/$name.log)"
  tail -n 3 "$logs/$name.log" | sed 's/^/         /'
fi
exit 0  # a failed run does not stop the others
