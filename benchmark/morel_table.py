"""MOReL's planner variants side by side, from finished morel.py runs: what the real return does, and whether the
model return runs away from it.

    python -m benchmark.morel_table benchmark/results/morel/runs benchmark/results/morel-clip/runs ... [--out FILE.md]

For each finished run (a run directory with a summary.json, or a run packed beside the directory): the set, the
variant (what its config changes against the official one), the final and best real return (raw, and normalized),
the ratio of the planner's model return to the real return at the end (the mean real return of the last `--last`
evaluations, the mean model return of the iterations since the evaluation before them), the share of model paths
halted by USAD over those iterations, and the USAD threshold. A ratio near 1 means the models predict what the env does;
far above 1, the policy earns in the models what it does not earn in the env.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmark.grid import read_runs


# the official configs' defaults (algorithms/morel.py CONFIGS) that a variant may change, and how it is named
DEFAULTS = {"brac": {"pessimism_coef": 0.5, "horizon": 1000}, "d4rl": {"pessimism_coef": 3.0, "horizon": 700}}
NOISY = ("pure", "eps-1", "eps-3", "gauss-1", "gauss-3")


def task_set(config: dict) -> str:
    """The data set a run trained on: its --dataset, or the file's `dataset` attribute (--dataset-path runs)."""
    kind = config.get("data_file", {}).get("dataset") if config.get("dataset_path") else None
    return str(kind or config.get("dataset", "?")).removesuffix("-unclipped")


def variant(config: dict) -> str:
    """What a run changes against its official config (brac for the noisy sets, d4rl otherwise): the data's action
    convention, the threshold rule and coefficient, the horizon, the HALT reward, clipping the models' actions."""
    kind = config.get("config", "auto")
    defaults = DEFAULTS[kind if kind in DEFAULTS else ("brac" if task_set(config) in NOISY else "d4rl")]
    parts = []
    if str(config.get("data_file", {}).get("dataset", config.get("dataset", ""))).endswith("-unclipped"):
        parts.append("data recorded unclipped (mjrl)")
    if config.get("threshold_rule", "code") != "code":
        parts.append(f"threshold {config['threshold_rule']} (beta {config.get('beta')})")
    elif config.get("pessimism_coef", defaults["pessimism_coef"]) != defaults["pessimism_coef"]:
        parts.append(f"threshold max / {config['pessimism_coef']:g}")
    if config.get("horizon", defaults["horizon"]) != defaults["horizon"]:
        parts.append(f"horizon {config['horizon']}")
    if str(config.get("halt_reward", "0")) != "0":
        parts.append(f"HALT reward {config['halt_reward']}")
    if config.get("clip_model_actions"):
        parts.append("model actions clipped")
    return ", ".join(parts) or "official default"


def run_row(name: str, record: dict, last: int) -> dict:
    """One finished run's row; the end is its last `last` evaluations and the iterations since the one before."""
    config, summary, records = record["config"], record["summary"], record["metrics"]
    evals = [r for r in records if "eval/return_mean" in r]
    since = evals[-last - 1]["step"] if len(evals) > last else 0
    train = [r for r in records if "train/model_return" in r]
    end = [r for r in train if r["step"] > since]
    threshold = next((r["train/threshold"] for r in records if "train/threshold" in r), None)
    best = max(evals, key=lambda r: r["eval/return_mean"])
    real_end = np.mean([r["eval/return_mean"] for r in evals[-last:]])
    return {"set": task_set(config), "variant": variant(config), "final": evals[-1]["eval/return_mean"],
            "final_norm": summary["final_normalized_score"], "best": best["eval/return_mean"],
            "best_norm": best["eval/normalized_score"], "best_at": best["step"],
            "ratio": np.mean([r["train/model_return"] for r in end]) / real_end,
            "halted": np.mean([r["train/halted_fraction"] for r in end]), "iterations": len(end),
            "threshold": threshold, "run": name}


def table(run_dirs: list[Path], last: int = 3) -> str:
    """The table's markdown: every finished morel run recorded under `run_dirs` (run directories or packed)."""
    rows = [run_row(name, record, last) for d in run_dirs for name, record in read_runs(d).items()
            if name.startswith("morel__") and record["summary"] is not None]
    if not rows:
        raise SystemExit(f"error: no finished morel runs under {', '.join(map(str, run_dirs))}.")
    rows.sort(key=lambda r: (r["set"], r["variant"] != "official default", r["variant"]))
    lines = [f"| set | variant | final: raw (normalized) | best: raw (normalized), iteration | model / real return, "
             f"last {last} evaluations | halted share over their iterations | USAD threshold |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        threshold = "–" if r["threshold"] is None else f"{r['threshold']:.4f}"
        lines.append(f"| {r['set']} | {r['variant']} | {r['final']:.0f} ({r['final_norm']:.1f}) | {r['best']:.0f} "
                     f"({r['best_norm']:.1f}), {r['best_at']} | {r['ratio']:.2f} | {100 * r['halted']:.1f} % | "
                     f"{threshold} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", type=Path)
    p.add_argument("--last", type=int, default=3, help="evaluations (and the iterations they cover) the end means over")
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    text = table(a.run_dirs, a.last)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
