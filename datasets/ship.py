"""Pick the behaviour policies a SAC run produced and ship them in datasets/policies/ with the manifest.

    python -m datasets.ship --env hopper [--run datasets/sac_runs/hopper_s0] [--eval-episodes 10]

Roles (see datasets/build.py):
- `medium`: the earliest snapshot whose normalized score is nearest D4RL's medium level
  (hopper 45, halfcheetah 40, walker2d 60, ant 80), within 10 points of the best match;
- `expert`: of the `--expert-candidates` snapshots with the best logged score (10 episodes each, so
  the single best is partly luck), the one with the best mean over `--expert-episodes` fresh episodes;
- `noisy`: the snapshot with return nearest 1000 (halfcheetah 4000): BRAC's partially trained pi_p;
- `replay`: the snapshots every `--replay-window` steps up to the medium one, to rebuild medium-replay.
Each chosen policy is re-evaluated over `--eval-episodes` stochastic episodes for the manifest.
"""
from __future__ import annotations

import argparse
import fcntl
import json
import shutil
from pathlib import Path

import numpy as np

from .envs import POLICY_DIR, check_env, normalized_score
from .policy import NumpyActor, evaluate, sha256

MEDIUM_TARGET = {"hopper": 45.0, "halfcheetah": 40.0, "walker2d": 60.0, "ant": 80.0}
NOISY_RETURN = {"hopper": 1000.0, "halfcheetah": 4000.0, "walker2d": 1000.0, "ant": 1000.0}


def choose(log: list[dict], env: str, roles: set[str]) -> dict[str, dict]:
    """The medium and noisy snapshots from the run's log (expert: `pick_expert`)."""
    picks = {}
    if "medium" in roles:
        target = MEDIUM_TARGET[env]
        gap = min(abs(r["normalized"] - target) for r in log)
        if gap > 10.0:
            raise SystemExit(f"error: no {env} snapshot is within 10 points of the medium level {target} yet "
                             f"(nearest: {gap:.1f} away); train longer before shipping medium or replay.")
        picks["medium"] = next(r for r in log if abs(r["normalized"] - target) <= gap + 1e-9)
    if "noisy" in roles:
        picks["noisy"] = min(log, key=lambda r: abs(r["return_mean"] - NOISY_RETURN[env]))
    return picks


def pick_expert(log: list[dict], score, candidates: int) -> tuple[dict, np.ndarray]:
    """The best of the `candidates` top logged snapshots by a fresh evaluation `score(step) -> returns`
    (the max of noisy 10-episode estimates overstates the snapshot it picks; a second look de-biases)."""
    top = sorted(log, key=lambda r: r["normalized"], reverse=True)[:candidates]
    results = [(rec, score(rec["step"])) for rec in top]
    for rec, rets in results:
        print(f"  expert candidate step {rec['step']}: logged {rec['return_mean']:.1f}, fresh "
              f"{rets.mean():.1f} ± {rets.std():.1f} over {len(rets)} episodes")
    return max(results, key=lambda rr: rr[1].mean())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True)
    p.add_argument("--run", default=None, help="SAC work dir (default datasets/sac_runs/<env>_s0)")
    p.add_argument("--roles", default="medium,expert,noisy,replay")
    p.add_argument("--replay-window", type=int, default=20_000)
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes of the manifest's return (not expert)")
    p.add_argument("--expert-candidates", type=int, default=5, help="top logged snapshots re-evaluated for expert")
    p.add_argument("--expert-episodes", type=int, default=30, help="fresh episodes per expert candidate")
    a = p.parse_args(argv)
    check_env(a.env)
    run = Path(a.run or Path(__file__).parent / "sac_runs" / f"{a.env}_s0")
    log = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    cfg = json.loads((run / "config.json").read_text())
    roles = set(a.roles.split(","))
    picks = choose(log, a.env, roles | ({"medium"} if "replay" in roles else set()))

    man_path = POLICY_DIR / "manifest.json"
    manifest = json.loads(man_path.read_text()) if man_path.exists() else {"envs": {}}
    entry = manifest["envs"].setdefault(a.env, {})
    out_dir = POLICY_DIR / a.env
    out_dir.mkdir(parents=True, exist_ok=True)

    def ship(step: int) -> dict:
        src = run / "snapshots" / f"actor_{step:07d}.npz"
        dst = out_dir / src.name
        shutil.copyfile(src, dst)
        return {"file": f"{a.env}/{dst.name}", "step": step, "sha256": sha256(dst)}

    fresh = {}
    if "expert" in roles:
        snap = lambda step: NumpyActor.load(run / "snapshots" / f"actor_{step:07d}.npz")
        picks["expert"], fresh["expert"] = pick_expert(
            log, lambda step: evaluate(snap(step), a.env, a.expert_episodes, seed=20_000), a.expert_candidates)
    for role in ("medium", "expert", "noisy"):
        if role not in roles:
            continue
        rec = ship(picks[role]["step"])
        rets = fresh.get(role)
        if rets is None:
            rets = evaluate(NumpyActor.load(POLICY_DIR / rec["file"]), a.env, a.eval_episodes)
        rec |= {"return_mean": round(float(rets.mean()), 1), "return_std": round(float(rets.std()), 1),
                "episodes": len(rets), "normalized_score": round(float(normalized_score(a.env, rets.mean())), 1),
                "sac_env_steps": picks[role]["step"]}
        entry[role] = rec
        print(f"{a.env} {role}: step {rec['step']}, return {rec['return_mean']} ± {rec['return_std']} "
              f"(normalized {rec['normalized_score']})")
    if "replay" in roles:
        # the replay data ends at the shipped medium policy (re-picked only when medium is re-shipped)
        medium_step = entry["medium"]["step"] if "medium" in entry else picks["medium"]["step"]
        steps = [s for s in range(0, medium_step, a.replay_window)]
        entry["replay"] = {"medium_step": medium_step, "start_steps": cfg["start_steps"], "window": a.replay_window,
                           "note": "rolled out in the proportions the SAC replay buffer received them",
                           "snapshots": [ship(s) for s in steps]}
        print(f"{a.env} replay: {len(steps)} snapshots up to step {medium_step}")
    # drop shipped files no role refers to any more
    used = {r["file"] for r in entry.values() if "file" in r} | {s["file"] for s in entry.get("replay", {}).get("snapshots", [])}
    for f in out_dir.glob("*.npz"):
        if f"{a.env}/{f.name}" not in used:
            f.unlink()
    # the training log beside the policies: every snapshot's evaluation, for provenance
    shutil.copyfile(run / "log.jsonl", out_dir / "sac_log.jsonl")
    shutil.copyfile(run / "config.json", out_dir / "sac_config.json")
    # only this env's entry is replaced, in the manifest as it is now (another env may have been shipped
    # while this one was evaluating), under a lock
    with open(POLICY_DIR / ".manifest.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        manifest = json.loads(man_path.read_text()) if man_path.exists() else {"envs": {}}
        manifest["envs"][a.env] = entry
        manifest["note"] = ("SAC behaviour policies (tanh-Gaussian 2x256, float16 weights); returns are of the "
                            "stochastic policy, as the datasets sample it.")
        tmp = man_path.with_name("manifest.json.tmp")
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
        tmp.replace(man_path)


if __name__ == "__main__":
    main()
