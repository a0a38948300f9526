"""A preset's runs as Slurm job arrays (benchmark.sh PRESET --slurm): one array per resource group.

    python -m benchmark.slurm PRESET --run-dir DIR [--only ...] [--tasks ...] [--data ...] [--dry-run]

A preset's `[PRESET.resources]` table gives each algorithm its CPUs, GPUs and time limit (`default` for the rest;
without the table: one CPU, 48 hours). The runs still to do are grouped by those, each group written to
DIR/commands-<time>-<i>.tsv and submitted as one array of benchmark/slurm.sbatch; --dry-run prints the sbatch lines
instead. Every array task may be requeued (preemption, or its time limit: the batch script asks Slurm to requeue
it a few minutes before the limit), and every run gets --resume, so a requeued run continues from its last
checkpoint. It returns once Slurm, asked three times in a row, lists none of the arrays' tasks as still to run, and
fails if a run then has no summary.json.
Partition, account and the like come from Slurm's own input variables (SBATCH_PARTITION, ...).
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from benchmark.grid import REPO, load_preset, record_prefix, runs
from benchmark.sources import Source

DEFAULT_RESOURCES = {"cpus": 1, "gpus": 0, "time": "48:00:00"}


def resources(preset: dict, algo: str) -> dict:
    table = preset.get("resources", {})
    return DEFAULT_RESOURCES | table.get("default", {}) | table.get(algo, {})


def sbatch_argv(res: dict, commands_file: Path, n: int, run_dir: Path) -> list[str]:
    """The sbatch command of one resource group's array of n runs."""
    return ["sbatch", "--wait", "--parsable", f"--array=0-{n - 1}", f"--cpus-per-task={res['cpus']}", f"--time={res['time']}",
            *([f"--gres=gpu:{res['gpus']}"] if res["gpus"] else []),
            f"--output={run_dir.resolve()}/logs/slurm-%A_%a.out",
            f"--export=ALL,OFFRL_COMMANDS={commands_file.resolve()},OFFRL_REPO={REPO}",
            str(REPO / "benchmark" / "slurm.sbatch")]


def groups(preset: dict, run_dir: Path, only=None, tasks=None, source: Source = Source("built")) -> list[tuple]:
    """[(resources, [name<TAB>command<TAB>record prefix lines])] of the runs still to do, one entry per distinct
    resources."""
    by_resources = defaultdict(list)
    for name, argv, done in runs(preset, run_dir, only, tasks, source):
        if not done:
            res = resources(preset, name.split("__")[0])
            argv[argv.index("--threads") + 1] = str(res["cpus"])  # the run uses the CPUs its array task holds
            prefix = record_prefix(name, source)  # the batch script skips a run whose record is finished
            by_resources[tuple(sorted(res.items()))].append(f"{name}\tpython {shlex.join(argv)}\t{prefix}")
    return [(dict(key), lines) for key, lines in by_resources.items()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("preset")
    p.add_argument("--run-dir", required=True)
    p.add_argument("--only", default="")
    p.add_argument("--tasks", default="")
    p.add_argument("--data", default="built")
    p.add_argument("--dry-run", action="store_true", help="print the sbatch lines, submit nothing")
    a = p.parse_args(argv)
    run_dir = Path(a.run_dir)
    only, tasks = set(filter(None, a.only.split(","))) or None, set(filter(None, a.tasks.split(","))) or None
    submissions, stamp = [], time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
    for i, (res, lines) in enumerate(groups(load_preset(a.preset), run_dir, only, tasks, Source.parse(a.data))):
        commands_file = run_dir / f"commands-{stamp}-{i}.tsv"  # a later submission never rewrites a queued array's
        submissions.append((sbatch_argv(res, commands_file, len(lines), run_dir), commands_file, lines))
    if a.dry_run:
        for cmd, _, lines in submissions:
            print(f"{shlex.join(cmd)}    # {len(lines)} runs: {', '.join(sorted({l.split('__')[0] for l in lines}))}")
        return 0
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    for _, commands_file, lines in submissions:
        commands_file.write_text("".join(line + "\n" for line in lines))
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for cmd, _, _ in submissions]
    codes = [proc.wait() for proc in procs]  # --wait: each sbatch returns when its array has finished ...
    for proc in procs:  # ... or, seen under load, while a requeued task waits to start again
        wait_for_array(proc.stdout.read().strip().split(";")[0])
    unfinished = [name for _, _, lines in submissions for name, _, prefix in (line.split("\t") for line in lines)
                  if not any(run_dir.glob(f"{prefix}__*/summary.json"))]
    if unfinished:
        print(f"error: {len(unfinished)} Slurm runs ended without a summary.json: {', '.join(unfinished)}; their "
              f"logs are in {run_dir / 'logs'}, and running the preset again resumes them", file=sys.stderr)
    return max(codes + [1 if unfinished else 0])


FINISHED_STATES = {"COMPLETED", "CANCELLED", "FAILED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY", "BOOT_FAIL", "DEADLINE"}


def array_finished(job_id: str) -> bool | None:
    """Whether every task of the array job has ended for good (a requeued task is PENDING or REQUEUED again); None
    when squeue did not answer (slurmctld busy). `-t all` also lists tasks that ended a few minutes ago; after
    that Slurm forgets the job ("Invalid job id")."""
    p = subprocess.run(["squeue", "-h", "-t", "all", "-j", job_id, "-o", "%T"], capture_output=True, text=True)
    if p.returncode != 0:
        return True if "invalid job id" in p.stderr.lower() else None
    return all(state in FINISHED_STATES for state in p.stdout.split())


def wait_for_array(job_id: str, poll_s: float = 5.0, confirmations: int = 3) -> None:
    """Until squeue answers, `confirmations` polls in a row, that none of the array job's tasks is pending, requeued
    or running: a requeued task is between states for a moment, and a busy controller may not answer."""
    if not job_id:
        return
    seen = 0
    while seen < confirmations:
        seen = seen + 1 if array_finished(job_id) else 0
        if seen < confirmations:
            time.sleep(poll_s)


if __name__ == "__main__":
    sys.exit(main())
