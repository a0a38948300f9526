#!/usr/bin/env bash
# The reproduction driver: expands a preset of benchmark/presets.toml (algorithms x tasks x seeds)
# into runs of the scripts' own CLI, runs them, and aggregates their summary.json / metrics.jsonl
# into a markdown table and learning-curve plots.
#
#   ./benchmark.sh smoke                  # seconds per run, every script (CI runs this)
#   ./benchmark.sh cpu --workers 2        # ~2 hours on a 2-core machine; the README shows its table
#   ./benchmark.sh paper --slurm          # the papers' protocol, as Slurm job arrays
#   ./benchmark.sh cpu --dry-run          # print the commands only
#   ./benchmark.sh cpu --check            # compare with tests/golden/benchmark_cpu.csv, exit 1 on regressions
#   ./benchmark.sh paper --data d4rl:DIR  # on the original D4RL v2 files in DIR (hopper-medium-replay-v2.hdf5, ...)
#   ./benchmark.sh paper --data minari    # on Minari datasets (mujoco/hopper/medium-v0, ...), MINARI_DATASETS_PATH
#
# Options: --workers N (local parallel runs, one torch thread each; default: number of cores)
#          --run-dir DIR (default runs/benchmark/PRESET, or PRESET-d4rl / PRESET-minari for those sources)
#          --only bc,cql (algorithms)   --tasks hopper-medium,... (some of the preset's tasks)
#          --data built|d4rl:DIR|minari (default built: this project's datasets, built on first use; the map to
#          D4RL file names and Minari ids is benchmark/data_sources.toml; every file or id is checked first)
#          --slurm (job arrays with the preset's per-algorithm resources, requeued runs resume; with --dry-run:
#          the sbatch lines)   --dry-run   --check
# Running again skips runs that already have a summary.json, so an interrupted benchmark resumes.
# A failed run is reported (its log is in RUN_DIR/logs/) and does not stop the others.
set -uo pipefail
cd "$(dirname "$0")"

PRESET=""; WORKERS=$(nproc); RUN_DIR=""; ONLY=""; TASKS=""; DATA=built; SLURM=0; DRY=0; CHECK=0
while [ $# -gt 0 ]; do
  case "$1" in
    --workers) WORKERS=$2; shift 2 ;;
    --run-dir) RUN_DIR=$2; shift 2 ;;
    --only) ONLY=$2; shift 2 ;;
    --tasks) TASKS=$2; shift 2 ;;
    --data) DATA=$2; shift 2 ;;
    --slurm) SLURM=1; shift ;;
    --dry-run) DRY=1; shift ;;
    --check) CHECK=1; shift ;;
    -h|--help) sed -n '2,/^set /p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    -*) echo "error: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) PRESET=$1; shift ;;
  esac
done
[ -n "$PRESET" ] || { echo "error: name a preset: smoke, cpu or paper (see --help)" >&2; exit 2; }
DATA=${DATA:-built}; SUFFIX=${DATA%%:*}; [ "$SUFFIX" = built ] && SUFFIX="" || SUFFIX="-$SUFFIX"
RUN_DIR=${RUN_DIR:-runs/benchmark/$PRESET$SUFFIX}
PY=${PYTHON:-python}
GRID=(-m benchmark.grid "$PRESET" --run-dir "$RUN_DIR" --only "$ONLY" --tasks "$TASKS" --data "$DATA")

if [ "$CHECK" = 1 ]; then
  exec $PY -m benchmark.aggregate "$PRESET" --run-dir "$RUN_DIR" --data "$DATA" --check
fi

$PY "${GRID[@]}" --check-data || exit 2  # every file or id the runs need, before anything is built or started
COMMANDS=$($PY "${GRID[@]}") || exit 2
ALL=$($PY "${GRID[@]}" --all | wc -l)
TODO=$(printf '%s' "$COMMANDS" | grep -c . || true)
echo "preset $PRESET on data $DATA: $ALL runs, $((ALL - TODO)) already done, $TODO to run -> $RUN_DIR"
if [ "$DRY" = 1 ]; then
  printf '%s\n' "$COMMANDS" | cut -f2
  [ "$SLURM" = 1 ] && $PY -m benchmark.slurm "$PRESET" --run-dir "$RUN_DIR" --only "$ONLY" --tasks "$TASKS" --data "$DATA" --dry-run
  exit 0
fi
mkdir -p "$RUN_DIR/logs"

# datasets first, once each, for the runs still to do (runs started side by side must not all build the same file)
SIZE_DATA=0
while IFS=$'\t' read -r env kind size; do
  if [ -n "$size" ]; then
    export OFFRL_DATA_DIR=${OFFRL_DATA_DIR:-$(realpath -m "$RUN_DIR/data")}; SIZE_DATA=1
    out="$OFFRL_DATA_DIR/offrl-$env-$kind-s0.hdf5"
    [ -f "$out" ] || $PY -m datasets.build --env "$env" --dataset "$kind" --size "$size" --out "$out" --quiet >/dev/null || exit 1
  else
    out="${OFFRL_DATA_DIR:-datasets/data}/offrl-$env-$kind-s0.hdf5"
    [ -f "$out" ] || { echo "building $out"; $PY -m datasets.build --env "$env" --dataset "$kind" --out "$out" >/dev/null || exit 1; }
  fi
done < <($PY "${GRID[@]}" --datasets)

START=$(date +%s)
SLURM_RC=0
if [ "$TODO" -gt 0 ]; then
  if [ "$SLURM" = 1 ]; then
    command -v sbatch >/dev/null || { echo "error: --slurm but sbatch is not on PATH" >&2; exit 2; }
    # one job array per resource group of the preset; returns when Slurm lists none of their tasks (requeued
    # runs resume from their checkpoints), failing if a run has no summary; the runs write a local run's files
    $PY -m benchmark.slurm "$PRESET" --run-dir "$RUN_DIR" --only "$ONLY" --tasks "$TASKS" --data "$DATA" || SLURM_RC=$?
  else
    printf '%s\n' "$COMMANDS" | OFFRL_RUN_DIR="$RUN_DIR" xargs -d '\n' -P "$WORKERS" -I{} bash benchmark/run_one.sh "{}"
  fi
fi
$PY -m benchmark.aggregate "$PRESET" --run-dir "$RUN_DIR" --data "$DATA" --elapsed $(( $(date +%s) - START )) || exit $?
exit "$SLURM_RC"
