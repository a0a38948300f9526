"""Does a dt.py run overfit its file? The action loss on the training file against held-out trajectories.

For each checkpoint of a dt.py run (RUN/checkpoint.pt, the copies of it kept beside it as RUN/checkpoint-*.pt,
and any file given with --checkpoint), the model in eval mode (dropout off) predicts the actions of a fixed set
of segments from two files: the training file, and a held-out file of the same kind built with another seed
(`python -m datasets.build --env E --dataset K --seed 1`: other episodes of the same behaviour policies, so the
same distribution). Both are standardised with the training file's statistics, as the run does. Segments are
drawn as in training (trajectories with probability proportional to length, a uniform start, padding masked), the
same segments for every checkpoint. A held-out loss that rises while the training loss falls is overfitting; the
normalized score at that step (from metrics.jsonl, where the step has an evaluation) is shown beside it. A run
overwrites checkpoint.pt every --checkpoint-every steps, so for a curve copy it aside as it goes
(`cp RUN/checkpoint.pt RUN/checkpoint-40000.pt`).

    python -m datasets.build --env hopper --dataset medium-replay --seed 1
    python -m benchmark.dt_heldout RUN_DIR [--heldout-seed 1] [--checkpoint FILE ...] [--out ROWS.json]
    python -m benchmark.dt_heldout RUN_DIR --train-file A.hdf5 --heldout-file B.hdf5   # any two files
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import fields
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def checkpoints(run_dir: Path, extra: list[Path] = ()) -> list[tuple[str, Path]]:
    """(label, file) for each checkpoint of the run: RUN/checkpoint.pt and RUN/checkpoint-*.pt, then the files in
    `extra`; each labelled with its file name."""
    return [(p.name, p) for p in [*sorted(run_dir.glob("checkpoint*.pt")), *map(Path, extra)]]


def restandardise(heldout, train) -> None:
    """Give the held-out segments the training file's state standardisation, as the run saw states."""
    raw = heldout.obs * heldout.obs_std + heldout.obs_mean
    heldout.obs = (raw - train.obs_mean) / train.obs_std
    heldout.obs_mean, heldout.obs_std = train.obs_mean, train.obs_std


def fixed_segments(segments, n_batches: int, batch_size: int, seed: int) -> list[tuple]:
    """n_batches batches drawn as in training, from a fixed seed: the same segments for every checkpoint."""
    import torch

    torch.manual_seed(seed)
    return [segments.sample(batch_size) for _ in range(n_batches)]


def mean_loss(dt, model, batches) -> float:
    import torch

    with torch.no_grad():
        losses = [dt.dt_loss(model(rtg, states, actions, timesteps), actions, mask).item()
                  for rtg, states, actions, timesteps, mask in batches]
    return sum(losses) / len(losses)


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path, help="a dt.py run directory (with config.json)")
    p.add_argument("--heldout-seed", type=int, default=1, help="build seed of the held-out file (training: 0)")
    p.add_argument("--train-file", type=Path, help="the training file (default: the run's --dataset-path or built file)")
    p.add_argument("--heldout-file", type=Path, help="the held-out file (default: the built file of --heldout-seed)")
    p.add_argument("--batches", type=int, default=50, help="batches of segments per file (batch size: the run's)")
    p.add_argument("--checkpoint", type=Path, action="append", default=[],
                   help="another checkpoint file of this run (repeat for several)")
    p.add_argument("--out", type=Path, help="also write the rows as JSON here")
    a = p.parse_args(argv)
    import torch

    sys.path.insert(0, str(REPO / "algorithms"))
    import dt

    if not (a.run_dir / "config.json").exists():
        raise SystemExit(f"error: {a.run_dir} has no config.json; pass a dt.py run directory.")
    config = json.loads((a.run_dir / "config.json").read_text())
    if config.get("algo") != "dt":
        raise SystemExit(f"error: {a.run_dir} is not a dt.py run (config.json's algo is {config.get('algo')!r}).")
    args = dt.Args(**{f.name: config[f.name] for f in fields(dt.Args) if f.name in config})
    data_dir = Path(os.environ.get("OFFRL_DATA_DIR", REPO / "datasets" / "data"))
    built = lambda seed: data_dir / f"offrl-{args.env}-{args.dataset}-s{seed}.hdf5"
    if config.get("minari_id") and not (a.train_file and a.heldout_file):
        raise SystemExit("error: the run trained on a Minari dataset; pass --train-file and --heldout-file.")
    if config.get("dataset_path") and not a.heldout_file:
        raise SystemExit(f"error: the run trained on --dataset-path {config['dataset_path']}; there is no built "
                         f"file of its kind to hold out, so pass --heldout-file.")
    files = {"train": a.train_file or Path(config.get("dataset_path") or built(0)),
             "heldout": a.heldout_file or built(a.heldout_seed)}
    for name, path in files.items():
        if path.exists():
            continue
        if (name == "train" and (a.train_file or config.get("dataset_path"))) or (name == "heldout" and a.heldout_file):
            raise SystemExit(f"error: {path} does not exist.")
        seed = 0 if name == "train" else a.heldout_seed
        raise SystemExit(f"error: {path} is missing; build it with python -m datasets.build --env {args.env} "
                         f"--dataset {args.dataset} --seed {seed}, or pass --{name}-file.")
    device = torch.device("cpu")
    loaded = {name: dt.load_hdf5(path) for name, path in files.items()}
    for d in loaded.values():  # as dt.py's load_data: actions recorded unclipped are scored as the env applied them
        if str(d["attrs"].get("actions_recorded", "as applied")) == "unclipped":
            d["actions"] = d["actions"].clip(-1.0, 1.0)
    train = dt.Segments(loaded["train"], args, device)
    heldout = dt.Segments(loaded["heldout"], args, device)
    restandardise(heldout, train)
    batches = {name: fixed_segments(s, a.batches, args.batch_size, seed=123)
               for name, s in (("train", train), ("heldout", heldout))}

    scores = {}
    metrics = a.run_dir / "metrics.jsonl"
    for line in metrics.read_text().splitlines() if metrics.exists() else []:
        row = json.loads(line)
        if "eval/normalized_score" in row:
            scores[row["step"]] = row["eval/normalized_score"]
    obs_dim, act_dim = train.obs.shape[1], train.actions.shape[1]
    rows, seen, found = [], set(), checkpoints(a.run_dir, a.checkpoint)
    if not found:
        raise SystemExit(f"error: no checkpoint*.pt in {a.run_dir} and no --checkpoint; a dt.py run keeps one with "
                         f"--save-model, and writes one every --checkpoint-every steps while it runs.")
    for label, path in found:
        saved = torch.load(path, weights_only=True, map_location="cpu")
        if saved["step"] in seen:
            continue
        seen.add(saved["step"])
        model = dt.DecisionTransformer(obs_dim, act_dim, args)
        model.load_state_dict(saved["model"])
        model.eval()
        rows.append({"step": saved["step"], "source": label, "train_loss": mean_loss(dt, model, batches["train"]),
                     "heldout_loss": mean_loss(dt, model, batches["heldout"]), "score": scores.get(saved["step"])})
    rows.sort(key=lambda r: r["step"])
    print(f"{a.run_dir.name}: action loss in eval mode on {a.batches} x {args.batch_size} fixed segments; "
          f"train = {files['train'].name}, held-out = {files['heldout'].name}")
    print("| step | checkpoint | train loss | held-out loss | held-out / train | normalized score at the step |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        score = "" if r["score"] is None else f"{r['score']:.1f}"
        print(f"| {r['step']:,} | {r['source']} | {r['train_loss']:.4f} | {r['heldout_loss']:.4f} | "
              f"{r['heldout_loss'] / r['train_loss']:.2f} | {score} |")
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
