#!/usr/bin/env bash
# One benchmark run: "name<TAB>command". Prints one line when it ends: which, how long, score.
# Used by benchmark.sh (local workers) and benchmark/slurm.sbatch (one array task each).
# The body is one function, read whole before it runs: editing this file cannot change a run in progress
# (bash reads a plain script as it goes, so an edit under a running copy executes a mix of the two).
run_one() {
  local line=$1
  local name=${line%%$'\t'*}
  local cmd=${line#*$'\t'}
  local logs="${OFFRL_RUN_DIR:-runs}/logs"
  mkdir -p "$logs"
  rm -f "$logs/$name.failed"  # a run that is still going is neither done nor failed
  local start
  start=$(date +%s)
  # appended: a resumed run (every run gets --resume) keeps the log of its earlier sittings
  echo "== $(date -u '+%Y-%m-%d %H:%M:%S UTC') $cmd" >> "$logs/$name.log"
  OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 bash -c "$cmd" >> "$logs/$name.log" 2>&1
  local rc=$?
  local secs=$(( $(date +%s) - start ))
  if [ $rc -eq 0 ]; then
    local score
    score=$(tail -n 1 "$logs/$name.log" | python -c "import json,sys; d=json.load(sys.stdin); s=d['final_normalized_score']; print('n/a' if s is None else f'{s:.1f}')" 2>/dev/null || echo "?")
    echo "done   $name  ${secs}s  normalized score $score"
  else
    echo "$rc" > "$logs/$name.failed"
    echo "FAILED $name  ${secs}s  exit $rc  (log: $logs/$name.log)"
    tail -n 3 "$logs/$name.log" | sed 's/^/         /'
  fi
}
run_one "$1"; exit 0  # a failed run does not stop the others
