"""MOReL's planner variants side by side, from finished morel.py runs: what the real return does, and whether the
model return runs away from it.

    python -m benchmark.morel_table benchmark/results/morel/runs benchmark/results/morel-clip/runs ... [--out FILE.md]

For each run (one row per run directory holding a summary.json): the set, the variant (from its config), the
final and best real return (raw, and normalized), the ratio of the planner's model return to the real return at
the end (both means over the last `--last` logged iterations and evaluations), the share of model paths halted by
USAD over those iterations, and the USAD threshold. A ratio near 1 means the models predict what the env does;
far above 1, the policy earns in the models what it does not earn in the env.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmark.grid import read_metrics


def variant(config: dict) -> str:
    """What a run changes against the official v2 default: the data's action convention, the threshold, clipping."""
    parts = []
    if str(config.get("dataset", "")).endswith("-unclipped"):
        parts.append("data recorded unclipped (mjrl)")
    coef = config.get("pessimism_coef")
    if coef not in (None, 0.5):
        parts.append(f"threshold max / {coef:g}")
    if config.get("clip_model_actions"):
        parts.append("model actions clipped")
    return ", ".join(parts) or "v2 default"


def run_row(run: Path, last: int) -> dict:
    config = json.loads((run / "config.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    records = read_metrics(run / "metrics.jsonl")
    evals = [r for r in records if "eval/return_mean" in r]
    train = [r for r in records if "train/model_return" in r]
    threshold = next((r["train/threshold"] for r in records if "train/threshold" in r), None)
    best = max(evals, key=lambda r: r["eval/return_mean"])
    real_end = np.mean([r["eval/return_mean"] for r in evals[-last:]])
    model_end = np.mean([r["train/model_return"] for r in train[-10 * last:]])  # the iterations those evals cover
    return {"set": str(config["dataset"]).removesuffix("-unclipped"), "variant": variant(config),
            "final": evals[-1]["eval/return_mean"], "final_norm": summary["final_normalized_score"],
            "best": best["eval/return_mean"], "best_norm": best["eval/normalized_score"], "best_at": best["step"],
            "ratio": model_end / real_end, "halted": np.mean([r["train/halted_fraction"] for r in train[-10 * last:]]),
            "threshold": threshold, "steps": summary["total_steps"], "run": run}


def table(run_dirs: list[Path], last: int = 3) -> str:
    rows = [run_row(p.parent, last) for d in run_dirs for p in sorted(d.glob("morel__*/summary.json"))]
    rows.sort(key=lambda r: (r["set"], r["variant"] != "v2 default", r["variant"]))
    lines = [f"| set | variant | final: raw (normalized) | best: raw (normalized), iteration | model / real return, "
             f"last {last} evaluations | halted share, last {10 * last} iterations | USAD threshold |",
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
