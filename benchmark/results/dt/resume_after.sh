#!/usr/bin/env bash
# after the process $1 ends, continue the dt preset's dt.py runs (each resumes from its last checkpoint)
cd "$(dirname "$0")/../../.."  # the repository root
while kill -0 "$1" 2>/dev/null; do sleep 30; done
./benchmark.sh dt --only dt --workers 1 --run-dir benchmark/results/dt/runs
