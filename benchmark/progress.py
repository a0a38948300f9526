"""Where the long benchmark runs stand: every unfinished run under benchmark/results/*/runs, with the step it
reached, the step its checkpoint resumes from, its last evaluation, its pace, and the command that continues it;
then, per preset, the runs not started yet.

    python -m benchmark.progress                   # benchmark/results
    python -m benchmark.progress runs/benchmark    # another root: ROOT/PRESET/runs/... or ROOT/PRESET/...

A run's checkpoint step is the last multiple of its --checkpoint-every at or below the last logged step (the
shared train() writes checkpoint.pt exactly there); without checkpoint.pt the run starts again from step 0.
The pace is the run's own steps per hour of wall time over its logged rows (evaluations included, sittings
joined), so "hours left" is an estimate at the load the run had, not a measurement.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from benchmark.grid import REPO, load_preset, runs


def run_state(d: Path) -> dict:
    """What one run directory says about itself (no torch needed)."""
    cfg = json.loads((d / "config.json").read_text())
    rows = [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()] if (d / "metrics.jsonl").exists() else []
    reached = rows[-1]["step"] if rows else 0
    every = cfg.get("checkpoint_every") or 0
    resume_at = (reached // every) * every if (d / "checkpoint.pt").exists() and every else 0
    evals = [r for r in rows if "eval/normalized_score" in r]
    timed = [r for r in rows if "wall_s" in r]
    pace = ((timed[-1]["step"] - timed[0]["step"]) / (timed[-1]["wall_s"] - timed[0]["wall_s"]) * 3600
            if len(timed) > 1 and timed[-1]["wall_s"] > timed[0]["wall_s"] else None)
    written = max((p.stat().st_mtime for p in d.iterdir() if p.is_file()), default=0.0)
    return {"name": d.name.rsplit("__", 1)[0], "dir": d, "finished": (d / "summary.json").exists(),
            "total": cfg["total_steps"], "reached": reached, "resume_at": resume_at,
            "last_eval": (evals[-1]["step"], evals[-1]["eval/normalized_score"]) if evals else None,
            "pace": pace, "idle_min": (time.time() - written) / 60}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", nargs="?", default=str(REPO / "benchmark" / "results"))
    a = p.parse_args(argv)
    root = Path(a.root)
    lines = ["| preset | run | steps reached / planned | resumes from | last eval (step) | pace, steps/h | hours left (est.) | last written |",
             "|---|---|---|---|---|---|---|---|"]
    commands, queued = [], []
    for preset_dir in sorted(d for d in root.iterdir() if d.is_dir()):
        run_dir = preset_dir / "runs" if (preset_dir / "runs").is_dir() else preset_dir
        states = [run_state(d) for d in sorted(run_dir.iterdir()) if (d / "config.json").exists()]
        try:
            preset = load_preset(preset_dir.name)
        except SystemExit:
            preset = None  # a results folder that is not a preset (a one-off check)
        if not states and preset is None:
            continue
        if not states:
            run_dir = preset_dir / "runs"  # a preset's folder before its first run (benchmark.sh's --run-dir)
        for s in (s for s in states if not s["finished"]):
            algo, task, _ = s["name"].split("__")
            pace = f"{s['pace']:,.0f}" if s["pace"] else ""
            left = f"{(s['total'] - s['resume_at']) / s['pace']:.1f}" if s["pace"] else ""
            ev = f"{s['last_eval'][1]:.1f} ({s['last_eval'][0]:,})" if s["last_eval"] else ""
            written = "now" if s["idle_min"] < 10 else f"{s['idle_min'] / 60:.1f} h ago"
            lines.append(f"| {preset_dir.name} | {s['name']} | {s['reached']:,} / {s['total']:,} | {s['resume_at']:,} | "
                         f"{ev} | {pace} | {left} | {written} |")
            if preset is not None:
                commands.append(f"./benchmark.sh {preset_dir.name} --only {algo} --tasks {task} --workers 1 "
                                f"--run-dir {run_dir.relative_to(REPO) if run_dir.is_relative_to(REPO) else run_dir}")
        if preset is not None:
            started = {s["name"] for s in states}
            todo = [name for name, _, done in runs(preset, run_dir) if not done and name not in started]
            if todo:
                queued.append(f"{preset_dir.name}: {len(todo)} not started ({', '.join(todo)})")
    print("\n".join(lines))
    if commands:
        print("\ncontinue (each resumes from its checkpoint; these also run the same algorithm's other seeds on that task):")
        print("\n".join(f"  {c}" for c in dict.fromkeys(commands)))
    if queued:
        print("\nnot started:")
        print("\n".join(f"  {q}" for q in queued))


if __name__ == "__main__":
    main()
