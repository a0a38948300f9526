"""GTI's success table from finished gti.py runs: every policy on every task, mean ± std over seeds.

    python -m benchmark.gti_table benchmark/results/gti/runs [more run dirs ...] [--out FILE.md]

Reads each run's last evaluation in metrics.jsonl (the keys eval/<policy>/<task>/success) and its
stage-2 collection record (stage2/rollout_success: the share of stage-1 rollouts from S_A that reached G_B).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmark.grid import read_metrics
from benchmark.gti_probe import load_gti

POLICIES = {"gcbc": "goal-conditioned BC (demonstrations)", "stage1": "GTI stage 1 (planner + subgoal policy)",
            "stage2": "GTI stage 2 (goal-conditioned, + kept rollouts)"}
TASKS = {"A": "task A (demonstrated)", "B": "task B (demonstrated)", "held_out": "S_A → G_B (held out)"}


def last_records(run: Path) -> tuple[dict, dict]:
    records = read_metrics(run / "metrics.jsonl")
    evals = [r for r in records if "eval/normalized_score" in r]
    collected = [r for r in records if "stage2/rollout_success" in r]
    return (evals[-1] if evals else {}), (collected[-1] if collected else {})


def table(run_dirs: list[Path]) -> str:
    lines = []
    for run_dir in run_dirs:
        runs = sorted(p.parent for p in run_dir.glob("gti__*/summary.json"))
        if not runs:
            lines.append(f"{run_dir}: no finished runs\n")
            continue
        cfg = json.loads((runs[0] / "config.json").read_text())
        finals = [last_records(r) for r in runs]
        planner = f"prior {cfg['prior']}, KL weight {cfg.get('kl_weight', 1.0)}, subgoal error " + (
            "in data stds" if cfg.get("subgoal_scale", "none") == "std" else "raw")  # runs before the option: raw, 1
        lines += [f"`{run_dir}`: {planner}, {cfg['total_steps']:,} steps ({cfg['stage2_steps']:,} of "
                  f"them stage 2), {cfg['eval_episodes']} episodes per policy and task, seeds "
                  f"{', '.join(str(json.loads((r / 'config.json').read_text())['seed']) for r in runs)}", "",
                  "| policy | " + " | ".join(TASKS.values()) + " |", "|---" * (len(TASKS) + 1) + "|"]
        refs = load_gti().TASK_REFS[cfg["env"]]  # the random policy's and the controller's success per task
        lines.append("| random (uniform actions; 100 episodes, the score's 0) | "
                     + " | ".join(f"{100 * refs[task][0]:.0f} %" for task in TASKS) + " |")
        for key, name in POLICIES.items():
            cells = []
            for task in TASKS:
                rates = [f[0].get(f"eval/{key}/{task}/success") for f in finals]
                rates = np.array([r for r in rates if r is not None]) * 100
                cells.append(f"{rates.mean():.0f} ± {rates.std():.0f} %" if len(rates) else "–")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        kept = np.array([f[1].get("stage2/rollout_success", np.nan) for f in finals]) * 100
        lines += ["", f"stage-1 rollouts from S_A that reached G_B (kept for stage 2): {np.mean(kept):.1f} ± "
                      f"{np.std(kept):.1f} % ({', '.join(f'{k:.1f} %' for k in kept)} per seed)", ""]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", type=Path)
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    text = table(a.run_dirs)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
