"""benchmark.sh: grid expansion, local runs of the smoke preset, resume, failures, aggregation, --check, Slurm;
and the analysis tools under benchmark/ (speed, curves, progress, dt_heldout, morel_probe)."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from benchmark.grid import load_preset
from tests.conftest import REPO, load_script, run_cli

SMOKE_ALGOS = sorted(p.stem for p in (REPO / "algorithms").glob("*.py"))  # the smoke preset covers every script
# the one task each script runs in the smoke preset (its tasks_by_algo: gti's maze, icq_ma's multi-agent hopper)
SMOKE_TASK = {algo: tasks[0] for algo, tasks in load_preset("smoke").get("tasks_by_algo", {}).items()}


def bench(*args, env=None, timeout=900):
    full = os.environ | {"OMP_NUM_THREADS": "1"} | (env or {})
    return subprocess.run(["bash", "benchmark.sh", *args], cwd=REPO, env=full, capture_output=True, text=True,
                          timeout=timeout)


def summaries(run_dir):
    return {p.parent.name.rsplit("__", 1)[0]: json.loads(p.read_text()) for p in run_dir.glob("*/summary.json")}


@pytest.fixture(scope="module")
def smoke_local(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("bench") / "smoke"
    p = bench("smoke", "--run-dir", str(run_dir), "--workers", "2")
    assert p.returncode == 0, p.stdout + p.stderr
    return run_dir, p.stdout


def test_dry_run_prints_every_command(tmp_path):
    p = bench("smoke", "--run-dir", str(tmp_path), "--dry-run")
    cmds = p.stdout.strip().splitlines()[1:]
    assert p.returncode == 0 and len(cmds) == len(SMOKE_ALGOS)
    assert all(c.startswith("python algorithms/") and "--threads 1" in c for c in cmds)
    assert not any(tmp_path.iterdir()), "a dry run writes nothing"


def test_tasks_option_picks_some_of_a_presets_tasks_and_names_the_valid_ones(tmp_path):
    """--tasks runs only the named tasks (with --only: one algorithm on one task); an unknown task lists the preset's."""
    p = bench("dt", "--only", "dt", "--tasks", "hopper-medium", "--run-dir", str(tmp_path), "--dry-run")
    cmds = p.stdout.strip().splitlines()[1:]
    assert p.returncode == 0 and len(cmds) == 1 and "--env hopper --dataset medium --seed 0" in cmds[0], p.stdout
    p = bench("dt", "--tasks", "hopper-mediun", "--run-dir", str(tmp_path), "--dry-run")
    assert p.returncode == 2 and "no task hopper-mediun; its tasks: hopper-medium, hopper-medium-replay" in p.stderr
    p = bench("smoke", "--only", "bc", "--tasks", "pointmaze-medium-crossing", "--run-dir", str(tmp_path), "--dry-run")
    assert p.returncode == 2 and "no task pointmaze-medium-crossing for bc; its tasks: hopper-medium" in p.stderr  # gti's only


def test_smoke_runs_every_script_and_reports_each(smoke_local):
    run_dir, out = smoke_local
    done = summaries(run_dir)
    assert sorted(k.split("__")[0] for k in done) == sorted(SMOKE_ALGOS)
    for algo in SMOKE_ALGOS:
        assert f"done   {algo}__{SMOKE_TASK.get(algo, 'hopper-medium')}__s0" in out
    assert f"{len(SMOKE_ALGOS)} runs with results, 0 failed" in out
    table = (run_dir / "report" / "results.md").read_text()
    assert all(f"| {a} | {SMOKE_TASK.get(a, 'hopper-medium')} |" in table for a in SMOKE_ALGOS)
    assert (run_dir / "report" / "hopper-medium.png").stat().st_size > 1000


def test_second_invocation_skips_finished_runs(smoke_local):
    run_dir, _ = smoke_local
    p = bench("smoke", "--run-dir", str(run_dir))
    assert p.returncode == 0 and f"{len(SMOKE_ALGOS)} already done, 0 to run" in p.stdout


def test_a_failed_run_is_reported_and_does_not_stop_the_others(tmp_path):
    presets = tmp_path / "presets.toml"
    presets.write_text('[t]\ndescription = "test"\ndataset_size = 2000\ntasks = ["hopper-medium"]\nseeds = [0]\n'
                       'common = ["--eval-episodes", "1"]\n[t.algos]\nbc = ["--total-steps", "5"]\n'
                       'cql = ["--total-steps", "5", "--precision", "fp8"]\n')
    p = bench("t", "--run-dir", str(tmp_path / "runs"), env={"OFFRL_PRESETS": str(presets)})
    assert p.returncode == 1
    assert "FAILED cql__hopper-medium__s0" in p.stdout and "--precision 'fp8' is not offered" in p.stdout
    assert "done   bc__hopper-medium__s0" in p.stdout and "1 failed" in p.stdout


def test_a_run_with_a_log_but_no_failure_mark_counts_as_not_run(tmp_path):
    """A run still going in another driver has a log and no summary: it is not a failure."""
    presets = tmp_path / "presets.toml"
    presets.write_text('[t]\ndescription = "test"\ntasks = ["hopper-medium"]\nseeds = [0]\ncommon = []\n'
                       '[t.algos]\nbc = ["--total-steps", "5"]\n')
    logs = tmp_path / "runs" / "logs"
    logs.mkdir(parents=True)
    (logs / "bc__hopper-medium__s0.log").write_text("step 1 ...\n")
    env = os.environ | {"OFFRL_PRESETS": str(presets)}
    agg = lambda: subprocess.run([sys.executable, "-m", "benchmark.aggregate", "t", "--run-dir", str(tmp_path / "runs")],
                                 cwd=REPO, env=env, capture_output=True, text=True)
    p = agg()
    assert p.returncode == 0 and "0 failed, 1 not run" in p.stdout, p.stdout + p.stderr
    (logs / "bc__hopper-medium__s0.failed").write_text("1\n")
    p = agg()
    assert p.returncode == 1 and "1 failed" in p.stdout and "failed: bc__hopper-medium__s0" in p.stdout


def test_check_passes_within_tolerance_and_names_regressions(smoke_local, monkeypatch, tmp_path):
    import benchmark.aggregate as agg

    run_dir, _ = smoke_local
    monkeypatch.setattr(agg, "GOLDEN", tmp_path)
    results, _ = agg.collect(agg.load_preset("smoke"), run_dir)
    path = agg.write_golden("smoke", results)
    assert agg.check("smoke", results) == 0
    rows = list(csv.DictReader(path.open()))
    rows[0]["expected_mean"] = str(float(rows[0]["expected_mean"]) + 50)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=rows[0].keys())
        w.writeheader()
        w.writerows(rows)
    assert agg.check("smoke", results) == 1


def test_same_budget_table_compares_at_the_largest_step_every_algorithm_evaluated():
    from benchmark.aggregate import common_budget

    summary = {}
    results = {("bc", "hopper-medium"): [(summary, [(1000, 10.0), (2000, 20.0), (3000, 30.0)]),
                                         (summary, [(1000, 12.0), (2000, 30.0), (3000, 31.0)])],
               ("cql", "hopper-medium"): [(summary, [(500, 5.0), (2000, 40.0), (4000, 60.0)])]}
    (row,) = [l for l in common_budget(results) if l.startswith("| hopper-medium")]
    assert row == "| hopper-medium | 2,000 | bc 25.0 ± 5.0 · cql 40.0 ± 0.0 |"
    assert common_budget({("bc", "t"): [(summary, [(1, 1.0)])], ("cql", "t"): [(summary, [(2, 1.0)])]}) == []


def test_table_shows_a_rate_under_one_per_second_to_three_significant_digits(monkeypatch, tmp_path):
    """MOReL's NPG iterations run at a few hundredths a second: the table shows 0.0253, not 0.0."""
    import benchmark.aggregate as agg

    presets = tmp_path / "presets.toml"
    presets.write_text('[t]\ndescription = "test"\ntasks = ["hopper-pure"]\nseeds = [0]\ncommon = []\n'
                       '[t.algos]\nmorel = []\nbc = []\n')
    monkeypatch.setenv("OFFRL_PRESETS", str(presets))
    summary = lambda ups: {"final_normalized_score": 10.0, "best_normalized_score": 20.0, "updates_per_s": ups,
                           "total_steps": 500}
    results = {("morel", "hopper-pure"): [(summary(0.025321), [(500, 10.0)])],
               ("bc", "hopper-pure"): [(summary(221.34), [(500, 10.0)])]}
    rows = [l for l in agg.table("t", agg.load_preset("t"), results).splitlines() if "| hopper-pure | 10.0" in l]
    assert sorted(r.split(" | ")[6] for r in rows) == ["0.0253", "221.3"]


def test_unfinished_runs_are_listed_with_their_progress(tmp_path, monkeypatch):
    """A run directory without summary.json (a run that continues in a later sitting) gets a row: steps done of
    the total, the last and the best evaluation so far; a finished run and a run not started get none."""
    import json as js

    import benchmark.aggregate as agg

    presets = tmp_path / "presets.toml"
    presets.write_text('[t]\ndescription = "test"\ntasks = ["hopper-medium", "hopper-medium-replay"]\nseeds = [0, 1]\n'
                       'common = []\n[t.algos]\ndt = ["--total-steps", "100000"]\n')
    monkeypatch.setenv("OFFRL_PRESETS", str(presets))
    runs = tmp_path / "runs"
    started = runs / "dt__hopper-medium__s0__20261213-000000-1"
    started.mkdir(parents=True)
    (started / "config.json").write_text(js.dumps({"total_steps": 100000}))
    lines = [{"step": 5000, "wall_s": 3600.0, "eval/normalized_score": 40.0}, {"step": 10000, "wall_s": 7200.0,
             "eval/normalized_score": 30.0}, {"step": 11000, "wall_s": 7800.0, "train/action_loss": 0.2}]
    (started / "metrics.jsonl").write_text("".join(js.dumps(l) + "\n" for l in lines))
    finished = runs / "dt__hopper-medium__s1__20261213-000000-2"
    finished.mkdir()
    (finished / "metrics.jsonl").write_text("")
    (finished / "summary.json").write_text("{}")
    rows = [l for l in agg.in_progress(agg.load_preset("t"), runs) if l.startswith("| dt__")]
    assert rows == ["| dt__hopper-medium__s0 | 11,000 / 100,000 | 30.0 at 10,000 | 40.0 | 2.2 |"]


def slurm_available() -> str | None:
    if shutil.which("sbatch") is None:
        return "sbatch is not installed (.ci/run installs slurm-wlm with benchmark/local_slurm.sh)"
    p = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    if p.returncode != 0 or not any(s in p.stdout for s in ("idle", "mixed", "alloc")):
        return f"no local Slurm node is up (sinfo: {(p.stdout + p.stderr).strip()[:200]})"
    return None


def test_smoke_through_local_slurm_collects_the_same_files(smoke_local, tmp_path):
    reason = slurm_available()
    if reason:
        pytest.skip(reason)
    run_dir, _ = smoke_local
    p = bench("smoke", "--run-dir", str(tmp_path / "slurm"), "--slurm")
    assert p.returncode == 0, p.stdout + p.stderr
    local, slurm = summaries(run_dir), summaries(tmp_path / "slurm")
    assert local.keys() == slurm.keys()
    for name in local:
        assert set(local[name]) == set(slurm[name])
        # one thread, fixed seeds: the same numbers on both paths
        assert local[name]["final_normalized_score"] == pytest.approx(slurm[name]["final_normalized_score"]), name
    assert (tmp_path / "slurm" / "report" / "results.md").exists()


REQUEUE_PRESET = """
[requeue]
description = "one bc run, long enough to be requeued part-way"
dataset_size = 5000
tasks = ["hopper-medium"]
seeds = [0]
common = ["--eval-episodes", "1", "--log-every", "250", "--eval-every", "3000", "--checkpoint-every", "1000"]
[requeue.algos]
bc = ["--total-steps", "6000"]
"""


def requeue_when_checkpointed(run_dir: Path, timeout: float = 300) -> str:
    """Wait for the Slurm run's first checkpoint, then requeue its array task as a preemption does; Slurm holds
    a requeued job for a couple of minutes, which the test lifts (StartTime=now). Returns the task's job id."""
    import time

    deadline = time.time() + timeout
    while not any(run_dir.glob("bc__*/checkpoint.pt")):
        assert time.time() < deadline, "the Slurm run wrote no checkpoint"
        time.sleep(0.2)
    job = subprocess.run(["squeue", "-h", "-n", "offline-rl", "-o", "%i"], capture_output=True, text=True).stdout.split()
    assert len(job) == 1, job
    subprocess.run(["scontrol", "requeue", job[0]], check=True)
    state = lambda: subprocess.run(["squeue", "-h", "-j", job[0], "-o", "%T"], capture_output=True, text=True).stdout
    while "PENDING" not in state():  # the killed task is still completing
        assert time.time() < deadline, f"the requeued job did not return to the queue: {state()}"
        time.sleep(0.5)
    subprocess.run(["scontrol", "update", f"jobid={job[0]}", "StartTime=now"], check=True)
    return job[0]


def test_a_requeued_slurm_run_resumes_and_ends_as_an_uninterrupted_one(tmp_path):
    """A run whose array task is requeued mid-way (preemption, or its time limit) starts again, continues from its
    last checkpoint (--resume) and ends with exactly the metrics of the same run uninterrupted."""
    reason = slurm_available()
    if reason:
        pytest.skip(reason)
    (tmp_path / "presets.toml").write_text(REQUEUE_PRESET)
    env = {"OFFRL_PRESETS": str(tmp_path / "presets.toml")}
    p = bench("requeue", "--run-dir", str(tmp_path / "local"), env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    slurm = tmp_path / "slurm"
    proc = subprocess.Popen(["bash", "benchmark.sh", "requeue", "--run-dir", str(slurm), "--slurm"], cwd=REPO,
                            env=os.environ | {"OMP_NUM_THREADS": "1"} | env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        requeue_when_checkpointed(slurm)
        out, _ = proc.communicate(timeout=600)
    finally:
        proc.kill()
    logs = "\n".join(f"--- {f.name}:\n{f.read_text()[-1500:]}" for f in sorted((slurm / "logs").glob("*")))
    assert proc.returncode == 0, out + logs
    log = (slurm / "logs" / "bc__hopper-medium__s0.log").read_text()
    assert log.count("== ") == 2 and "resumed " in log, log[-2000:]  # two starts, the second from the checkpoint
    rows = {}
    for name in ("local", "slurm"):
        (d,) = (tmp_path / name).glob("bc__*/metrics.jsonl")
        rows[name] = [{k: v for k, v in json.loads(l).items() if k != "wall_s"} for l in d.read_text().splitlines()]
    assert rows["slurm"] == rows["local"]


FAKE_SQUEUE = """#!/usr/bin/env bash
n=$(( $(cat "$0.calls" 2>/dev/null || echo 0) + 1 )); echo $n > "$0.calls"
answer=$(sed -n "${n}p" "$0.answers")
case "$answer" in
  timeout) echo "slurm_load_jobs error: Socket timed out on send/recv operation" >&2; exit 1 ;;
  invalid) echo "slurm_load_jobs error: Invalid job id specified" >&2; exit 1 ;;
  *) printf '%s\\n' $answer ;;
esac
"""


@pytest.mark.parametrize("answers, calls", [
    (["timeout", "", "PENDING", "COMPLETED", "RUNNING COMPLETED", "COMPLETED", "CANCELLED COMPLETED", "FAILED"], 8),
    (["REQUEUED", "invalid", "invalid", "invalid"], 4),
])
def test_the_slurm_wait_returns_only_once_squeue_has_said_three_times_that_no_task_is_left(tmp_path, monkeypatch,
                                                                                            answers, calls):
    """A requeued task may be listed as nothing for a moment and a busy controller may not answer: neither ends the
    wait, only three answers in a row with every task ended (or the job forgotten by Slurm)."""
    from benchmark.slurm import wait_for_array

    squeue = tmp_path / "squeue"
    squeue.write_text(FAKE_SQUEUE)
    squeue.chmod(0o755)
    (tmp_path / "squeue.answers").write_text("\n".join(answers) + "\n")
    monkeypatch.setenv("PATH", f"{tmp_path}:{os.environ['PATH']}")
    wait_for_array("42", poll_s=0)
    assert int((tmp_path / "squeue.calls").read_text()) == calls


def test_slurm_dry_run_prints_one_array_per_resource_group(tmp_path):
    p = bench("paper", "--only", "bc,dt", "--tasks", "hopper-medium", "--slurm", "--dry-run", "--run-dir", str(tmp_path))
    assert p.returncode == 0, p.stderr
    lines = [l for l in p.stdout.splitlines() if l.startswith("sbatch ")]
    assert len(lines) == 2 and all("--wait" in l and "benchmark/slurm.sbatch" in l for l in lines)
    bc_line, dt_line = sorted(lines, key=lambda l: "dt" in l.split("#")[1])
    assert "--array=0-3 --cpus-per-task=1 --time=48:00:00 --output=" in bc_line and "--gres" not in bc_line
    assert "--array=0-3 --cpus-per-task=4 --time=24:00:00 --gres=gpu:1" in dt_line
    assert not any(tmp_path.iterdir()), "a dry run writes nothing"


def test_speed_driver_rejects_bad_input_with_a_clear_error(tmp_path):
    from benchmark import speed

    with pytest.raises(SystemExit, match="build it with"):
        speed.main(["--data", str(tmp_path / "missing.hdf5")])
    data = tmp_path / "d.hdf5"
    data.write_bytes(b"")
    with pytest.raises(SystemExit, match="no speed settings for 'nope'"):
        speed.main(["--data", str(data), "--algos", "nope"])


def test_speed_driver_defaults_to_the_repository_peer_and_takes_another(tmp_path):
    import ast

    from benchmark import speed

    assert speed.PEER == REPO / "benchmark" / "peers" / "d3rlpy_peer.py" and speed.PEER.exists()
    tree = ast.parse(speed.PEER.read_text())
    (algos,) = [ast.literal_eval(n.value) for n in tree.body
                if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", None) == "ALGOS"]
    assert {m[2][0] for m in speed.MATCHED.values() if m[2]} <= set(algos), "the peer knows every matched algo"
    (configs,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "paper_config"]
    branches = {n.comparators[0].value for n in ast.walk(configs) if isinstance(n, ast.Compare)
                and getattr(n.left, "id", None) == "algo" and isinstance(n.comparators[0], ast.Constant)}
    assert set(algos) <= branches, f"paper_config has no settings for {set(algos) - branches}"
    data = tmp_path / "d.hdf5"
    data.write_bytes(b"")
    with pytest.raises(SystemExit, match="peer script .*elsewhere.py does not exist"):
        speed.main(["--data", str(data), "--peer-python", sys.executable, "--peer-script",
                    str(tmp_path / "elsewhere.py")])


def test_curves_reads_unfinished_runs_and_plots_them(tmp_path):
    """benchmark.curves shows runs still going (no summary.json) beside finished ones."""
    from benchmark import curves

    for name, finished, rows in [("cql__walker2d-medium-replay__s0__x", False,
                                  [{"step": 1000, "train/q_data": 1.0, "train/cql_gap": 3.0},
                                   {"step": 2000, "eval/normalized_score": 5.0}]),
                                 ("bc__walker2d-medium-replay__s0__x", True,
                                  [{"step": 1000, "eval/normalized_score": 20.0}, {"step": 2000, "eval/normalized_score": 30.0}])]:
        d = tmp_path / "runs" / name
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"algo": name.split("__")[0], "env": "walker2d",
                                                   "dataset": "medium-replay", "seed": 0, "total_steps": 4000}))
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if finished:
            (d / "summary.json").write_text("{}")
    curves.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    table = (tmp_path / "out" / "curves.md").read_text()
    assert "| cql | walker2d-medium-replay | 0 | 2,000 / 4,000 | 5.0 | 5.0 | no |" in table
    assert "| bc | walker2d-medium-replay | 0 | 2,000 / 4,000 | 30.0 | 30.0 | yes |" in table
    evals = (tmp_path / "out" / "evals.md").read_text()
    assert "| 1,000 | (20.0) |  |\n| 2,000 | (30.0) |  |" in evals and "| 2,000 | (5.0) |  |" in evals
    assert (tmp_path / "out" / "curves.png").exists() and (tmp_path / "out" / "diagnostics.png").exists()


def test_curves_compares_run_directories_by_their_preset_name(tmp_path):
    """Two presets' runs of the same algorithm and task are two rows (and curves), labelled by the preset folder."""
    from benchmark import curves

    for preset, score in [("morel-d4rl", 70.0), ("morel-d4rl-clip", 60.0)]:
        d = tmp_path / preset / "runs" / "morel__hopper-medium__s0__x"
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"algo": "morel", "env": "hopper", "dataset": "medium", "seed": 0,
                                                   "total_steps": 20}))
        (d / "metrics.jsonl").write_text(json.dumps({"step": 10, "eval/normalized_score": score}) + "\n")
    curves.main([str(tmp_path / "morel-d4rl" / "runs"), str(tmp_path / "morel-d4rl-clip" / "runs"),
                 "--out", str(tmp_path / "out"), "--xscale", "linear"])
    table = (tmp_path / "out" / "curves.md").read_text()
    assert "| morel (morel-d4rl) | hopper-medium | 0 | 10 / 20 | 70.0 | 70.0 | no |" in table
    assert "| morel (morel-d4rl-clip) | hopper-medium | 0 | 10 / 20 | 60.0 | 60.0 | no |" in table


def test_curves_keep_each_algorithm_in_one_colour_across_panels(tmp_path, monkeypatch):
    """An algorithm has one colour in every panel, even where an algorithm sorting before it has no run on a task
    (the panels once coloured by order within each panel, so `bc` and `morel` swapped colours)."""
    import matplotlib.figure
    from benchmark import curves

    for algo, data in [("bc", "eps-1"), ("morel", "eps-1"), ("morel", "pure")]:
        d = tmp_path / "runs" / f"{algo}__hopper-{data}__s0__x"
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"algo": algo, "env": "hopper", "dataset": data, "seed": 0,
                                                   "total_steps": 20}))
        (d / "metrics.jsonl").write_text(json.dumps({"step": 10, "eval/normalized_score": 1.0}) + "\n")
    saved = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
    curves.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    colour = defaultdict(set)  # algorithm -> the colours of its mean curves over both panels
    for ax in saved[0].axes:
        for line in ax.get_lines():
            if not line.get_label().startswith("_"):
                colour[line.get_label().split(" (")[0]].add(line.get_color())
    assert set(colour) == {"bc", "morel"} and all(len(c) == 1 for c in colour.values()), dict(colour)
    assert colour["bc"] != colour["morel"]


def test_curves_only_and_tasks_pick_some_runs(tmp_path):
    """--only keeps the named algorithms (whatever their preset label), --tasks the named tasks; a filter that
    keeps nothing is a clear error."""
    from benchmark import curves

    for preset, algo, data in [("a", "bc", "pure"), ("a", "morel", "pure"), ("a", "morel", "eps-1"), ("b", "morel", "pure")]:
        d = tmp_path / preset / "runs" / f"{algo}__hopper-{data}__s0__x"
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"algo": algo, "env": "hopper", "dataset": data, "seed": 0,
                                                   "total_steps": 20}))
        (d / "metrics.jsonl").write_text(json.dumps({"step": 10, "eval/normalized_score": 1.0}) + "\n")
    dirs = [str(tmp_path / "a" / "runs"), str(tmp_path / "b" / "runs")]
    curves.main([*dirs, "--out", str(tmp_path / "out"), "--only", "morel", "--tasks", "hopper-pure"])
    rows = [l for l in (tmp_path / "out" / "curves.md").read_text().splitlines() if l.startswith("| ") and "---" not in l]
    assert rows[1:] == ["| morel (a) | hopper-pure | 0 | 10 / 20 | 1.0 | 1.0 | no |",
                        "| morel (b) | hopper-pure | 0 | 10 / 20 | 1.0 | 1.0 | no |"]
    with pytest.raises(SystemExit, match="no run under .* matches --only cql"):
        curves.main([*dirs, "--out", str(tmp_path / "out"), "--only", "cql"])


def test_curves_lists_every_evaluation_with_a_column_group_per_dt_target(tmp_path):
    """evals.md: one row per evaluation (log-only rows skipped), return ± std (normalized) and length; DT's targets
    each get their own columns, highest first, and its untargeted copy of the first target is not repeated."""
    from benchmark import curves

    d = tmp_path / "runs" / "dt__hopper-medium-replay__s0__x"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"algo": "dt", "env": "hopper", "dataset": "medium-replay", "seed": 0,
                                               "total_steps": 100000}))
    ev = {f"eval/{k}@{t}": v for t, base in ((3600, 600.0), (1800, 900.0))
          for k, v in (("return_mean", base), ("return_std", 40.0), ("normalized_score", base / 30),
                       ("length_mean", base / 3))}
    rows = [{"step": 5000, "train/loss": 0.3}, {"step": 10000, **ev, "eval/normalized_score": 20.0}]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    curves.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    table = (tmp_path / "out" / "evals.md").read_text().splitlines()
    assert table[2] == ("| step | return ± std (normalized) (target 3600) | episode length (target 3600) | "
                        "return ± std (normalized) (target 1800) | episode length (target 1800) |")
    assert table[4:] == ["| 10,000 | 600 ± 40 (20.0) | 200 | 900 ± 40 (30.0) | 300 |"]


def test_progress_reads_checkpoints_and_tells_running_stopped_and_fitting_runs_apart(tmp_path, capsys, monkeypatch):
    """benchmark.progress: the resume step is checkpoint.pt's own (not the last logged step: a run killed during an
    evaluation logged past its checkpoint), a MOReL fit checkpoint shows the fit's epochs, a run without a
    checkpoint restarts, a live process running a run gets no command, the preset's runs without a directory
    are listed as not started, and so are presets with no folder at all; a run with a stopped.txt shows its reason
    and gets no command."""
    import time

    import torch

    from benchmark import progress

    (tmp_path / "presets.toml").write_text('[long]\ntasks = ["hopper-medium", "hopper-medium-replay"]\nseeds = [0, 1]\n'
                                           '[long.algos]\ndt = []\nmorel = []\n'
                                           '[later]\ntasks = ["hopper-medium"]\nseeds = [0]\n[later.algos]\ncql = []\n')
    monkeypatch.setenv("OFFRL_PRESETS", str(tmp_path / "presets.toml"))
    runs = tmp_path / "results" / "long" / "runs"
    rows = [{"step": 1000, "wall_s": 100.0}, {"step": 10000, "wall_s": 1000.0, "eval/normalized_score": 20.0},
            {"step": 12000, "wall_s": 1900.0}]
    for name, env_dataset, checkpoint, metrics in [
            ("dt__hopper-medium-replay__s0__x", ("hopper", "medium-replay"), {"step": 10000}, rows),
            ("dt__hopper-medium__s1__x", ("hopper", "medium"), None, rows),
            ("morel__hopper-medium__s0__x", ("hopper", "medium"), {"step": 0, "fit_progress": {"epochs": 5, "seconds": 600.0}}, []),
            ("morel__hopper-medium-replay__s0__x", ("hopper", "medium-replay"), {"step": 10000}, rows)]:
        d = runs / name
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"algo": name.split("__")[0], "env": env_dataset[0], "dataset": env_dataset[1],
                                                   "seed": int(name.split("__")[2][1:]), "total_steps": 100000}))
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in metrics) + '{"step": 12500, "wal')
        if checkpoint:
            torch.save(checkpoint, d / "checkpoint.pt")
    (runs / "morel__hopper-medium-replay__s0__x" / "stopped.txt").write_text("its question is answered (README)\n")
    old = time.time() - 2 * 3600
    for f in (runs / "dt__hopper-medium-replay__s0__x").iterdir():
        os.utime(f, (old, old))
    # a live process with dt.py's arguments for the medium run, started from the results folder with a relative --run-dir
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "algorithms/dt.py", "--env", "hopper",
                             "--dataset", "medium", "--seed", "1", "--run-dir", "long/runs"], cwd=tmp_path / "results")
    # Popen can return before the child's /proc entry shows its new command line (seen under load): wait for it
    deadline = time.time() + 10
    while b"algorithms/dt.py" not in Path(f"/proc/{live.pid}/cmdline").read_bytes() and time.time() < deadline:
        time.sleep(0.01)
    try:
        progress.main([str(tmp_path / "results")])
    finally:
        live.kill()
    out = capsys.readouterr().out
    # 11,000 steps in 1,800 s = 22,000 steps/h; 90,000 steps left from the checkpoint at 10,000: 4.1 h
    assert ("| long | dt__hopper-medium-replay__s0 | 12,000 / 100,000 | 10,000 | 20.0 (10,000) | 22,000 | 4.1 | "
            "stopped, last written 2.0 h ago |") in out
    assert "| long | dt__hopper-medium__s1 | 12,000 / 100,000 | no checkpoint: restarts in a new run dir | 20.0 (10,000) | 22,000 |  | running |" in out
    assert "| long | morel__hopper-medium__s0 | 0 / 100,000 | dynamics fit, 5 epochs done (120 s each) |  |  |  |" in out
    assert f"./benchmark.sh long --only dt --tasks hopper-medium-replay --workers 1 --run-dir {runs}" in out
    assert "--only dt --tasks hopper-medium --workers" not in out, "no second process for a run that is running"
    assert ("long: 4 not started (dt__hopper-medium__s0, dt__hopper-medium-replay__s1, morel__hopper-medium__s1, "
            "morel__hopper-medium-replay__s1)") in out
    assert "presets with no folder under results/ yet: later (1 run)" in out
    assert "| morel__hopper-medium-replay__s0 | 12,000 / 100,000 | 10,000 | 20.0 (10,000) | 22,000 | 4.1 | stopped on purpose: its question is answered (README) |" in out
    assert "--only morel --tasks hopper-medium-replay" not in out, "no command for a run stopped on purpose"


def test_read_metrics_skips_only_a_cut_short_last_line(tmp_path):
    """The one metrics.jsonl reader of the benchmark tools: a last line without its newline (a run killed mid-write)
    is skipped, blank lines are ignored, and a damaged line before the end stops with the file and line number."""
    from benchmark.grid import read_metrics

    path = tmp_path / "metrics.jsonl"
    assert read_metrics(path) == []
    path.write_text('{"step": 1}\n\n{"step": 2}\n{"step": 3, "wal')
    assert read_metrics(path) == [{"step": 1}, {"step": 2}]
    path.write_text('{"step": 1}\n{"step": 2}\n')
    assert read_metrics(path) == [{"step": 1}, {"step": 2}]
    path.write_text('{"step": 1}\n{"step": 2, "wal\n{"step": 3}\n')
    with pytest.raises(SystemExit, match="line 2: not JSON"):
        read_metrics(path)


def test_published_scores_name_known_scripts_and_tasks_and_normalize_raw_returns():
    import tomllib

    from benchmark.aggregate import PUBLISHED, published
    from benchmark.grid import split_task
    from datasets.envs import ENVS, check_kind

    table = tomllib.loads(PUBLISHED.read_text())
    for section, rows in table.items():  # "bc" or a variant "bc --top-fraction 0.1": the script comes first
        assert (REPO / "algorithms" / f"{section.split()[0]}.py").exists(), section
        for task in rows:
            env, kind = split_task(task)
            assert env in ENVS and check_kind(kind, env) == kind, task
    # a raw return R shows as 100 (R - random) / (expert - random) with the D4RL hopper references
    _, random_return, expert_return = ENVS["hopper"]
    expected = 100 * (3642 - random_return) / (expert_return - random_return)
    assert published("morel", "hopper-pure") == f"{expected:.1f} (MOReL paper, raw 3642)"
    assert published("dt", "hopper-medium") == "67.6 (DT paper) · 65.1 (CORL)"
    assert published("icq", "hopper-medium") == ""
    assert published("bc", "hopper-medium", "bc --top-fraction 0.1") == "65.9 (DT paper)"
    # every preset's published_as names one of its algorithms and a section of the table
    presets = tomllib.loads((REPO / "benchmark" / "presets.toml").read_text())
    for name, preset in presets.items():
        for algo, section in preset.get("published_as", {}).items():
            assert algo in preset["algos"] and section in table and section.split()[0] == algo, (name, algo, section)


def test_preset_flags_name_each_runs_own_env_dataset_and_seed():
    """{env}, {dataset} and {seed} in a preset's flag become the run's own (a per-run file such as the fitted
    models a planner variant reuses); a flag without them passes unchanged."""
    from benchmark.grid import runs

    preset = {"tasks": ["hopper-eps-1", "halfcheetah-2x3-medium"], "seeds": [0, 2], "common": ["--note", "{seed}"],
              "algos": {"morel": ["--clip-model-actions", "--dynamics-from", "d/{env}-{dataset}-s{seed}.pt"]}}
    got = {name: argv[-3:] for name, argv, _ in runs(preset, Path("/nonexistent"))}
    assert [argv[-4] for _, argv, _ in runs(preset, Path("/nonexistent"))] == ["0", "2", "0", "2"]  # common too
    flag = ["--clip-model-actions", "--dynamics-from"]
    assert got == {"morel__hopper-eps-1__s0": [*flag, "d/hopper-eps-1-s0.pt"],
                   "morel__hopper-eps-1__s2": [*flag, "d/hopper-eps-1-s2.pt"],
                   "morel__halfcheetah-2x3-medium__s0": [*flag, "d/halfcheetah-2x3-medium-s0.pt"],
                   "morel__halfcheetah-2x3-medium__s2": [*flag, "d/halfcheetah-2x3-medium-s2.pt"]}
    assert preset["algos"]["morel"][-1] == "d/{env}-{dataset}-s{seed}.pt"  # the preset itself is left as it was


def test_datasets_lists_only_the_runs_still_to_do(tmp_path, capsys):
    """benchmark.sh builds what `grid --datasets` lists before any run starts: a finished run's dataset is not
    listed (a resumed benchmark on a fresh machine must not rebuild it); --all lists every run's, each file once."""
    from benchmark.grid import main

    finished = tmp_path / "morel__hopper-eps-1__s0__20261218-000000-1"
    finished.mkdir()
    (finished / "summary.json").write_text("{}")
    main(["morel-clip", "--run-dir", str(tmp_path), "--datasets"])
    assert capsys.readouterr().out.splitlines() == ["hopper\teps-3\t", "hopper\tgauss-1\t", "hopper\tgauss-3\t"]
    main(["morel-clip", "--run-dir", str(tmp_path), "--datasets", "--all"])
    assert capsys.readouterr().out.splitlines()[0] == "hopper\teps-1\t"


def test_every_preset_command_parses_with_its_scripts_options():
    """Each run of every preset in benchmark/presets.toml parses with its script's Args (a misspelt or removed
    option fails here, not hours into a benchmark)."""
    import importlib.util
    import tomllib

    import tyro

    from benchmark.grid import REPO as root
    from benchmark.grid import runs

    modules, checked = {}, set()
    for name, preset in tomllib.loads((root / "benchmark" / "presets.toml").read_text()).items():
        for _, argv, _ in runs(preset, Path("/nonexistent")):
            script, flags = argv[0], tuple(argv[1:])
            if (script, flags) in checked:
                continue
            checked.add((script, flags))
            if script not in modules:
                spec = importlib.util.spec_from_file_location(f"preset_check_{Path(script).stem}", root / script)
                modules[script] = importlib.util.module_from_spec(spec)
                sys.modules[spec.name] = modules[script]
                spec.loader.exec_module(modules[script])
            try:
                tyro.cli(modules[script].Args, args=list(flags))
            except SystemExit as e:
                raise AssertionError(f"preset {name}: {script} {' '.join(flags)} does not parse") from e
    assert len(checked) > 20


def test_dt_heldout_compares_the_run_on_its_file_and_another(tiny_dataset, tmp_path):
    """benchmark.dt_heldout: on the training file itself as the "held-out" file the two losses are equal (the same
    segments, restandardised with the same statistics); on another build seed's file they differ."""
    import torch

    from benchmark import dt_heldout

    dt = load_script("dt")
    train, other = tiny_dataset("hopper", "medium", seed=0), tiny_dataset("hopper", "medium", seed=1)
    run_cli(["algorithms/dt.py", "--dataset-path", str(train), "--threads", "1", "--device", "cpu", "--batch-size",
             "8", "--context-len", "5", "--n-layer", "1", "--embed-dim", "32", "--total-steps", "6", "--eval-episodes",
             "0", "--save-model", "--run-dir", str(tmp_path)])
    (run,) = tmp_path.glob("dt__*")
    (same,) = dt_heldout.main([str(run), "--heldout-file", str(train), "--batches", "3"])
    assert same["step"] == 6 and same["source"] == "checkpoint.pt" and same["train_loss"] > 0
    assert same["heldout_loss"] == pytest.approx(same["train_loss"], rel=1e-6)
    (row,) = dt_heldout.main([str(run), "--heldout-file", str(other), "--batches", "3"])
    assert row["train_loss"] == same["train_loss"] and row["heldout_loss"] != pytest.approx(row["train_loss"], rel=1e-3)
    with pytest.raises(SystemExit, match="no config.json"):
        dt_heldout.main([str(tmp_path)])
    with pytest.raises(SystemExit, match="pass --heldout-file"):  # a --dataset-path run has no built kind to hold out
        dt_heldout.main([str(run)])
    # the held-out states get the training file's standardisation
    args = dt.Args(context_len=5)
    train_segments = dt.Segments(dt.load_hdf5(train), args, torch.device("cpu"))
    other_data = dt.load_hdf5(other)
    other_segments = dt.Segments(other_data, args, torch.device("cpu"))
    assert not torch.allclose(other_segments.obs_mean, train_segments.obs_mean)
    dt_heldout.restandardise(other_segments, train_segments)
    raw = torch.as_tensor(other_data["observations"][:len(other_segments.obs)])
    torch.testing.assert_close(other_segments.obs, (raw - train_segments.obs_mean) / train_segments.obs_std)


def test_dt_heldout_reads_the_checkpoints_of_the_run_dir_and_those_named(tmp_path):
    """The run's checkpoint.pt and the copies kept beside it (checkpoint-*.pt), then each --checkpoint file, each
    labelled with its file name; nothing else (no git history)."""
    from benchmark import dt_heldout

    run = tmp_path / "runs" / "dt__x"
    run.mkdir(parents=True)
    for name in ("checkpoint.pt", "checkpoint-5.pt", "checkpoint-10.pt", "other.pt"):
        (run / name).write_bytes(b"")
    (tmp_path / "elsewhere.pt").write_bytes(b"")
    found = dt_heldout.checkpoints(run, [tmp_path / "elsewhere.pt"])
    assert [label for label, _ in found] == ["checkpoint-10.pt", "checkpoint-5.pt", "checkpoint.pt", "elsewhere.pt"]
    assert found[-1][1] == tmp_path / "elsewhere.pt"


def test_morel_probe_replays_the_evaluation_and_reports_lengths(tiny_dataset, tmp_path):
    """benchmark.morel_probe runs the saved policy as the script's evaluation does (same seeds, clipped actions): its
    mean return and length are the run's last eval/return_mean and eval/length_mean."""
    import numpy as np

    from benchmark import morel_probe

    data = str(tiny_dataset("hopper", "pure"))
    run_cli(["algorithms/morel.py", "--dataset-path", data, "--threads", "1", "--device", "cpu", "--fit-epochs", "1",
             "--model-hidden", "32", "--horizon", "20", "--paths-per-model", "4", "--bc-epochs", "1",
             "--total-steps", "2", "--eval-every", "2", "--eval-episodes", "2", "--save-model",
             "--run-dir", str(tmp_path)])
    (run,) = tmp_path.glob("morel__*")
    last = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines() if "eval/return_mean" in l][-1]
    rows = morel_probe.main([str(run / "checkpoint.pt"), "--episodes", "2"])
    assert np.mean([r["return"] for r in rows]) == pytest.approx(last["eval/return_mean"], rel=1e-5)
    assert np.mean([r["length"] for r in rows]) == last["eval/length_mean"]
    assert all(r["ended"] in ("fell", "time limit") and r["relative_model_error"] > 0 for r in rows)
    assert all(len(r[k]) == 4 for r in rows for k in ("open_loop_end", "closed_loop_end", "closed_loop_clipped_end"))
    with pytest.raises(SystemExit, match="no config.json"):
        morel_probe.main([str(tmp_path / "elsewhere.pt")])


def test_morel_probe_disc_is_the_scripts_disc_on_the_data(tiny_dataset, tmp_path, capsys):
    """--disc recomputes USAD's disc over the dataset as morel.py does when it sets the threshold: its max and mean
    are the run's train/disc_max and train/disc_mean, the threshold is max / --pessimism-coef, and the disc along
    each real path first exceeds the threshold where the probe says USAD halts."""
    import numpy as np

    from benchmark import morel_probe

    data = str(tiny_dataset("hopper", "pure"))
    run_cli(["algorithms/morel.py", "--dataset-path", data, "--threads", "1", "--device", "cpu", "--fit-epochs", "1",
             "--model-hidden", "32", "--horizon", "20", "--paths-per-model", "4", "--bc-epochs", "1",
             "--total-steps", "1", "--eval-every", "1", "--eval-episodes", "2", "--save-model", "--velocity-scale", "0.5",
             "--pessimism-coef", "2.0", "--run-dir", str(tmp_path)])
    (run,) = tmp_path.glob("morel__*")
    fit = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    rows, disc = morel_probe.main([str(run / "checkpoint.pt"), "--episodes", "2", "--disc"])
    assert disc["max"] == pytest.approx(fit["train/disc_max"], rel=1e-5)
    assert disc["mean"] == pytest.approx(fit["train/disc_mean"], rel=1e-5)
    assert disc["threshold"] == pytest.approx(disc["max"] / 2.0, rel=1e-6)
    assert disc["q50"] <= disc["q90"] <= disc["q99"] <= disc["q999"] <= disc["max"]
    for r in rows:
        assert len(r["disc"]) == r["length"]
        above = np.flatnonzero(np.asarray(r["disc"]) > disc["threshold"])
        assert r["first_halt_step"] == (int(above[0]) if len(above) else None)
    assert "disc over the data" in capsys.readouterr().out


def test_morel_probe_extrapolation_by_hand():
    """Three identical linear models f(s, a) = s + a W with rows of W of norm 5: on in-range data actions the
    change against the clipped action is 0 and the one-step error 0 (s' = s + a W); with one entry at +-L it is
    5 (L - 1) on every row; the models never disagree, so nothing is halted at a positive threshold and everything
    at a negative one. A policy whose samples all leave the bounds adds a row of its own."""
    import torch

    from benchmark import morel_probe

    W = torch.tensor([[3.0, 4.0], [4.0, -3.0]])
    model = lambda obs, actions: ((obs + actions @ W).expand(3, -1, -1), None)
    obs, actions = torch.randn(6, 2), torch.rand(6, 2) * 2 - 1
    rows = morel_probe.extrapolation_rows(model, obs, actions, obs + actions @ W, 0.1, levels=(2.0, 5.0))
    assert [r["actions"] for r in rows] == ["data (in range)", "one entry at +-2", "one entry at +-5"]
    assert rows[0]["change"] == 0.0 and rows[0]["error"] == pytest.approx(0.0, abs=1e-6)
    assert [r["change"] for r in rows[1:]] == [pytest.approx(5.0), pytest.approx(20.0)]
    assert all(r["disc"] == 0.0 and r["halted"] == 0.0 and r["rows"] == 6 for r in rows)
    assert all(r["halted"] == 1.0 for r in morel_probe.extrapolation_rows(model, obs, actions, obs, -1.0, (2.0,)))

    class OutOfRange(torch.nn.Module):  # mean 3 on the first entry, std ~0: every sample leaves the bounds
        log_std = torch.full((2,), -20.0)

        def forward(self, s):
            return torch.tensor([3.0, 0.0]).expand(len(s), -1)

    (policy_row,) = morel_probe.extrapolation_rows(model, obs, actions, obs, 0.1, (), policy=OutOfRange())[1:]
    assert policy_row["actions"] == "the policy's samples out of range (6 of 6)"
    assert policy_row["change"] == pytest.approx(2.0 * 5.0, rel=1e-4)


def test_morel_probe_extrapolation_on_data_recorded_unclipped():
    """Data with actions out of range (the *-unclipped kinds): the probe adds a row for those data rows alone and
    sets the levels on the clipped actions. A model that saturates as the env does, f(s, a) = s + clip(a) W, shows
    no change anywhere and no one-step error; the linear model of the test above shows, on the out-of-range rows,
    the change ||(a - clip(a)) W|| = 5 x 0.5 (one entry at 1.5) and, at each level, 5 (L - 1) as on in-range data."""
    import torch

    from benchmark import morel_probe

    W = torch.tensor([[3.0, 4.0], [4.0, -3.0]])
    saturating = lambda obs, actions: ((obs + actions.clamp(-1, 1) @ W).expand(3, -1, -1), None)
    linear = lambda obs, actions: ((obs + actions @ W).expand(3, -1, -1), None)
    obs, actions = torch.randn(6, 2), torch.rand(6, 2) * 2 - 1
    actions[:2, 0] = torch.tensor([1.5, -1.5])
    next_obs = obs + actions.clamp(-1, 1) @ W  # the env applied the clipped action
    rows = morel_probe.extrapolation_rows(saturating, obs, actions, next_obs, 0.1, levels=(3.0,))
    assert [r["actions"] for r in rows] == ["data, as recorded", "data rows with an entry out of range (2 of 6)",
                                            "one entry at +-3"]
    assert [r["rows"] for r in rows] == [6, 2, 6]
    assert all(r["change"] == pytest.approx(0.0, abs=1e-6) for r in rows)
    assert rows[0]["error"] == pytest.approx(0.0, abs=1e-6) and rows[1]["error"] == pytest.approx(0.0, abs=1e-6)
    rows = morel_probe.extrapolation_rows(linear, obs, actions, next_obs, 0.1, levels=(3.0,))
    assert rows[1]["change"] == pytest.approx(2.5) and rows[1]["error"] == pytest.approx(2.5)
    assert rows[2]["change"] == pytest.approx(10.0)
    # every entry at 1.5: the level moves one entry of the clipped action (5 x 2), not of the recorded one
    # (which would leave the other entry at 1.5: 5 x sqrt(2^2 + 0.5^2))
    everywhere = torch.full((6, 2), 1.5)
    rows = morel_probe.extrapolation_rows(linear, obs, everywhere, obs + W.sum(0), 0.1, levels=(3.0,))
    assert rows[1]["actions"] == "data rows with an entry out of range (6 of 6)"
    assert rows[2]["change"] == pytest.approx(10.0)


def test_morel_probe_extrapolation_runs_on_a_dynamics_file(tiny_dataset, tmp_path, capsys):
    """--extrapolation on a run's dynamics.pt (no policy needed): the data's row has no change and the threshold is
    the run's own (max disagreement / --pessimism-coef over the data)."""
    from benchmark import morel_probe

    data = str(tiny_dataset("hopper", "pure"))
    run_cli(["algorithms/morel.py", "--dataset-path", data, "--threads", "1", "--device", "cpu", "--fit-epochs", "1",
             "--model-hidden", "32", "--horizon", "20", "--paths-per-model", "4", "--bc-epochs", "1",
             "--total-steps", "1", "--eval-episodes", "0", "--pessimism-coef", "2.0", "--run-dir", str(tmp_path)])
    (run,) = tmp_path.glob("morel__*")
    fit = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    rows, threshold = morel_probe.main([str(run / "dynamics.pt"), "--extrapolation", "--rows", "300", "--levels", "2,4"])
    assert threshold == pytest.approx(fit["train/disc_max"] / 2.0, rel=1e-5)
    assert [r["rows"] for r in rows] == [300, 300, 300] and rows[0]["change"] == 0.0 and rows[0]["error"] > 0
    assert all(r["change"] > 0 and 0.0 <= r["halted"] <= 1.0 for r in rows[1:])
    assert "| one entry at +-4 | 300 |" in capsys.readouterr().out


def test_morel_probe_disc_table_by_hand():
    """disc_table on a handmade path: median, q90, max and its step, the last 50 steps, the steps above the data's
    mean + std (0-based first) and above its max."""
    from benchmark import morel_probe

    data = {"threshold": 0.5, "mean": 0.1, "std": 0.1, "q50": 0.1, "q90": 0.2, "q99": 0.3, "q999": 0.4, "max": 0.3}
    disc = [0.1] * 60 + [0.25, 0.4, 0.1, 0.35]  # above mean + std (0.2) at 60, 61, 63; above max (0.3) at 61, 63
    (line,) = morel_probe.disc_table(data, [{"length": 64, "disc": disc}])[4:]
    assert line == "| 0 | 64 | 0.1000 | 0.1000 | 0.4000 (61) | 0.1000 | 0.4000 | 3 (60) | 2 |"


def test_morel_probe_model_paths_end_where_the_predicted_state_turns_unhealthy():
    """A handmade ensemble: the hopper's height changes by -0.1 + 0.04 relu(a_0) a step from 1.25, and the policy's
    a_0 is 2. Fed the real actions (zero) every path ends unhealthy at step 6 (height 0.65 < 0.7); closed loop with
    the action unclipped at step 28 (-0.02 a step), clipped to 1 at step 10 (-0.06); with a threshold below every
    disagreement each path halts at step 0 and so does not end unhealthy."""
    import torch

    from benchmark import morel_probe

    morel = load_script("morel")
    model = morel.DynamicsEnsemble(11, 3, 4, 8, learn_reward=False)
    policy = morel.GaussianMLPPolicy(11, 3, 8, -0.25)
    with torch.no_grad():
        for layer in model.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        model.layers[0].weight[:, 11, 0] = 1.0  # hidden unit 0 = relu(a_0) (inputs: 11 state entries, then a)
        model.layers[1].weight[:, 0, 0] = 1.0
        model.layers[2].weight[:, 0, 0] = 0.04  # into the height's change
        model.out_shift.zero_()[0] = -0.1
        policy.net[-1].weight.zero_()
        policy.net[-1].bias.copy_(torch.tensor([2.0, 0.0, 0.0]))
    start = torch.zeros(11)
    start[0] = 1.25
    paths = lambda **kw: morel_probe.model_paths(model, "hopper", start, 1.0, **kw)
    assert paths(actions=torch.zeros(50, 3)) == ([6] * 4, [None] * 4)
    assert paths(policy=policy, horizon=50) == ([28] * 4, [None] * 4)
    assert paths(policy=policy, horizon=50, clip=True) == ([10] * 4, [None] * 4)
    assert paths(policy=policy, horizon=20) == ([None] * 4, [None] * 4)  # the horizon comes first
    model.threshold.fill_(-1.0)
    assert paths(policy=policy, horizon=50) == ([None] * 4, [0] * 4)
    with pytest.raises(ValueError, match="exactly one"):
        paths(horizon=5)


def test_s4rl_augment_magnitudes_covers_every_augmentation(tiny_dataset):
    """benchmark.s4rl_augment_magnitudes: a row per augmentation of s4rl_cql.py; the adversarial sign step of
    adv_eps taken in standardised units moves each standardised entry by exactly adv_eps."""
    from benchmark import s4rl_augment_magnitudes as magnitudes

    script = magnitudes.load_script()
    rows = magnitudes.main(["--file", str(tiny_dataset("hopper", "medium")), "--samples", "200"])
    assert list(rows) == list(script.AUGMENTATIONS) and all(raw >= 0 and norm >= 0 for raw, norm in rows.values())
    assert rows["adversarial"][1] == pytest.approx(script.Args().adv_eps, rel=1e-2)


def test_check_compares_a_run_only_with_the_reference_of_its_precision(monkeypatch, tmp_path):
    import benchmark.aggregate as agg

    monkeypatch.setattr(agg, "GOLDEN", tmp_path)
    run = lambda score, precision: ({"final_normalized_score": score, "precision": precision}, [])
    reference = {("cql", "hopper-medium"): [run(50.0, "bf16"), run(52.0, "bf16")]}
    rows = list(csv.DictReader(agg.write_golden("t", reference).open()))
    assert [(r["algo"], r["precision"], r["expected_mean"]) for r in rows] == [("cql", "bf16", "51.00")]
    assert agg.check("t", {("cql", "hopper-medium"): [run(51.5, "bf16")]}) == 0
    # an fp32 run far from the bf16 reference is not a regression of it: there is nothing to compare it with
    assert agg.check("t", {("cql", "hopper-medium"): [run(5.0, "fp32")]}) == 0
    assert agg.check("t", {("cql", "hopper-medium"): [run(5.0, "bf16")]}) == 1
    assert agg.check("t", {}) == 1  # no finished runs at all
