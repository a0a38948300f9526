"""Build a D4RL-style dataset locally from the shipped behaviour policies.

    python -m datasets.build --env hopper --dataset medium [--size N] [--seed S] [--out FILE]

The last line printed is the written file's path. Kinds:

- D4RL kinds: `random` (uniform actions), `medium`, `expert`, `medium-replay`, `medium-expert`.
- Noisy kinds of the MOReL paper (defined in BRAC, Wu et al. 2019), from a partially trained policy
  pi_p (return ~1000, halfcheetah ~4000): `pure` (pi_p alone), `eps-1` / `eps-3` (with probability
  0.1 / 0.3 a uniform random action instead of pi_p's), `gauss-1` / `gauss-3` (N(0, 0.1^2) /
  N(0, 0.3^2) noise added to pi_p's sampled action, then clipped to [-1 + 1e-3, 1 - 1e-3]).
  As in BRAC's official data configs (behavior_regularized_offline_rl/brac/configs/dcfg_*.py), a
  noisy kind is a mixture collected in three consecutive parts: 20% uniform random actions, 40% pi_p,
  40% noisy pi_p (`--noisy-mix brac`, the default); `--noisy-mix none` gives 100% noisy pi_p, the
  single-policy reading of the definition (file name tagged `-nomix`). Each noisy kind has an `*-unclipped`
  twin (pure-unclipped, ...) recorded as mjrl's sampler records MOReL's official data: pi_p read as a
  linear-output Gaussian (its sample without the tanh), the Gaussian noise added unclipped, the action
  recorded as drawn and applied clipped to the action space by the env (attribute `actions_recorded`).

Actions are sampled from the stochastic policy, as D4RL did. `terminals` mark true terminations;
`timeouts` mark time-limit ends and the cut at the end of the data. `medium-replay` is rebuilt,
not shipped: the SAC run's replay buffer up to the medium checkpoint is reproduced by rolling out
the snapshots saved along that run, each for the share of env steps it stands for (uniform random
actions for SAC's first `start_steps`). `medium-expert` is D4RL's stitching: medium cut at its last
complete episode, then expert. Output is deterministic for a seed (same bytes) for one package set.
The policy's forward pass adds its products in a fixed order without BLAS (builder 3; BLAS picks its
kernel, and so the order of each sum, by CPU, and a rollout grows a last-bit difference into other
episodes), so the actions should not depend on the CPU; MuJoCo and numpy's float64 tanh/exp are the
remaining places where they could. Each file records where it was built (`built_with_*`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from .envs import (ENVS, MAZE_KINDS, NOISY_KINDS, POLICY_DIR, UNCLIPPED_KINDS, check_env, check_kind, data_dir,
                   make_env, normalized_score)
from .load import platform_record
from .policy import NumpyActor, sha256
from .progress import progress

BUILDER_VERSION = "3"  # 3: the behaviour policy's forward pass without BLAS (datasets/policy.py)
DEFAULT_SIZE = 1_000_000
# What a file of each kind is made of changes rarely; when it does, that kind's recipe version goes up
# and files built by an older recipe are stale (`--check`). The noisy kinds became BRAC's mixture
# (eps/gauss 2), then every kind that rolls out a policy moved to its BLAS-free forward pass (+1):
# the same recipe and seed now give the same actions on any CPU, and other bytes than before. The crossing's
# tasks moved to a shared corridor run in the same direction (2).
RECIPE_VERSION = {"random": 1, "medium": 2, "expert": 2, "medium-replay": 2, "medium-expert": 2,
                  "pure": 2, "eps-1": 3, "eps-3": 3, "gauss-1": 3, "gauss-3": 3, "maze2d": 1, "crossing": 2}
RECIPE_VERSION |= {k: 1 for k in UNCLIPPED_KINDS}
NOISY_MIX = {"brac": (0.2, 0.4, 0.4), "none": (0.0, 0.0, 1.0)}  # uniform random, pi_p, noisy pi_p
# the shipped roles each kind rolls out (medium-replay: the replay snapshots)
KIND_ROLES = {"random": [], "medium": ["medium"], "expert": ["expert"], "medium-expert": ["medium", "expert"]}
KIND_ROLES |= {k: ["noisy"] for k in NOISY_KINDS + UNCLIPPED_KINDS}
GAUSS_CLIP = 1.0 - 1e-3  # BRAC's GaussianRandomSoftPolicy clips 1e-3 inside the action bounds


def load_manifest() -> dict:
    path = POLICY_DIR / "manifest.json"
    if not path.exists():
        raise SystemExit(f"error: {path} is missing; the behaviour policies ship with the repository.")
    return json.loads(path.read_text())


def policy_entry(env: str, role: str) -> dict:
    man = load_manifest()
    if env not in man.get("envs", {}) or role not in man["envs"][env]:
        have = ", ".join(man.get("envs", {}).get(env, {}).keys()) or "none"
        raise SystemExit(f"error: no '{role}' behaviour policy for {env} in datasets/policies/manifest.json "
                         f"(this env has: {have}). Train one with `python -m datasets.sac --env {env}` "
                         f"and add it with `python -m datasets.ship`.")
    return man["envs"][env][role]


def default_path(env: str, kind: str, size: int | None, seed: int, noisy_mix: str = "brac") -> Path:
    """Named `offrl-...` so a built file cannot be mistaken for an original D4RL file."""
    mixed = noisy_kind(kind) in NOISY_KINDS[1:]
    tag = ("" if size is None else f"-n{size}") + ("-nomix" if noisy_mix != "brac" and mixed else "")
    return data_dir() / f"offrl-{env}-{kind}{tag}-s{seed}.hdf5"


def noisy_kind(kind: str) -> str:
    """The noisy kind an `*-unclipped` kind records differently (pure-unclipped -> pure); other kinds unchanged."""
    return kind.removesuffix("-unclipped")


def rollout(env_name: str, actor: NumpyActor | None, n: int, rng: np.random.Generator, seed: int,
            eps: float = 0.0, gauss: float = 0.0, desc: str = "", quiet: bool = False, unclipped: bool = False) -> dict:
    """n transitions from one env; the last step is flagged as a timeout if its episode is cut. unclipped: mjrl's
    sampler, the policy's Gaussian sample without the tanh (and the Gaussian noise) recorded as drawn, the env
    stepped with it clipped to the action space."""
    env = make_env(env_name)
    low, high = env.action_space.low, env.action_space.high
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    out = {"observations": np.empty((n, obs_dim), np.float32), "actions": np.empty((n, act_dim), np.float32),
           "rewards": np.empty(n, np.float32), "next_observations": np.empty((n, obs_dim), np.float32),
           "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}
    episode = 0
    obs, _ = env.reset(seed=seed)
    for i in progress(n, desc or env_name, quiet):
        if actor is None:
            act = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        else:
            act = actor.act(obs, rng, squash=not unclipped)
            if eps > 0 and rng.random() < eps:
                act = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
            if gauss > 0:
                act = act + gauss * rng.standard_normal(act_dim).astype(np.float32)
                act = act if unclipped else np.clip(act, -GAUSS_CLIP, GAUSS_CLIP)
        next_obs, r, term, trunc, _ = env.step(np.clip(act, low, high) if unclipped else act)
        out["observations"][i], out["actions"][i], out["rewards"][i] = obs, act, r
        out["next_observations"][i], out["terminals"][i], out["timeouts"][i] = next_obs, term, trunc and not term
        obs = next_obs
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    if not (out["terminals"][-1] or out["timeouts"][-1]):
        out["timeouts"][-1] = True  # the data ends mid-episode: a time-limit end, not a termination
    env.close()
    return out


def concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def cut_last_episode(data: dict) -> dict:
    """Drop the trailing incomplete episode (one that ended by the data's own cut)."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    last = ends[-2] + 1 if len(ends) > 1 else len(data["rewards"])
    return {k: (v[:last] if isinstance(v, np.ndarray) else v) for k, v in data.items()}


def complete_episode_returns(data: dict) -> np.ndarray:
    """Returns of the complete episodes (the trailing cut one dropped, unless it is the only one)."""
    closed = (data["terminals"] | data["timeouts"]).sum() > 1
    return episode_returns(cut_last_episode(data) if closed else data)


def episode_returns(data: dict) -> np.ndarray:
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    sums = np.add.reduceat(data["rewards"].astype(np.float64), np.r_[0, ends[:-1] + 1]) if len(ends) else []
    return np.asarray(sums)


def build(env: str, kind: str, size: int | None = None, seed: int = 0, out: str | Path | None = None,
          quiet: bool = False, noisy_mix: str = "brac") -> Path:
    check_env(env)
    check_kind(kind, env)
    if noisy_mix not in NOISY_MIX:
        raise SystemExit(f"error: unknown --noisy-mix '{noisy_mix}'. Choose one of: {', '.join(NOISY_MIX)}.")
    rng = np.random.default_rng(seed)
    attrs = {"env": env, "env_id": ENVS[env][0], "dataset": kind, "seed": seed, "builder_version": BUILDER_VERSION,
             "recipe_version": RECIPE_VERSION[kind]}
    # what the bytes could depend on besides the recipe and seed (package versions; the CPU, for what the
    # forward pass does not pin down); not part of `--check`: a file from another machine is the same recipe
    attrs |= {f"built_with_{k}": v for k, v in platform_record().items()}
    policies = []

    def actor_for(role: str | dict):
        """The shipped policy of a role (or a manifest entry: a replay snapshot), its sha256 checked."""
        entry = policy_entry(env, role) if isinstance(role, str) else role
        path = POLICY_DIR / entry["file"]
        if sha256(path) != entry["sha256"]:
            raise SystemExit(f"error: {path} does not match its sha256 in the manifest; restore it from git.")
        policies.append(f"{entry['file']}:{entry['sha256']}")
        return NumpyActor.load(path)

    n = size or DEFAULT_SIZE
    if kind == "maze2d":
        from .maze import rollout_maze2d
        data = rollout_maze2d(env, n, rng, seed, quiet=quiet)
        attrs["behaviour_policy_note"] = "waypoint controller (datasets/maze.py), action noise N(0, 0.5^2)"
    elif kind == "crossing":
        from .maze import CROSSING_EPISODES, build_crossing
        episodes = CROSSING_EPISODES if size is None else max(2, round(size / 250))  # ~125 steps an episode
        data, task_attrs = build_crossing(env, rng, seed, episodes, quiet=quiet)
        attrs |= task_attrs | {"behaviour_policy_note": "waypoint controller (datasets/maze.py), action noise "
                                                         "N(0, 0.5^2); episodes end at the goal (terminal)"}
    elif kind == "random":
        data = rollout(env, None, n, rng, seed, desc=f"{env}-random", quiet=quiet)
    elif kind in ("medium", "expert"):
        data = rollout(env, actor_for(kind), n, rng, seed, desc=f"{env}-{kind}", quiet=quiet)
    elif kind == "medium-expert":
        medium = cut_last_episode(rollout(env, actor_for("medium"), n, rng, seed, desc=f"{env}-medium", quiet=quiet))
        expert = rollout(env, actor_for("expert"), n, rng, seed + 1_000_000, desc=f"{env}-expert", quiet=quiet)
        data = concat([medium, expert])
    elif kind == "medium-replay":
        replay = policy_entry(env, "replay")
        total = replay["medium_step"]
        scale = (size / total) if size else 1.0  # a smaller --size keeps the proportions
        parts, start = [], 0
        n_random = int(round(replay["start_steps"] * scale))
        if n_random:
            parts.append(rollout(env, None, n_random, rng, seed, desc=f"{env}-replay random", quiet=quiet))
        snaps = replay["snapshots"]
        for j, snap in enumerate(snaps):
            lo = max(snap["step"], replay["start_steps"])
            hi = snaps[j + 1]["step"] if j + 1 < len(snaps) else total
            count = int(round(hi * scale)) - int(round(lo * scale))
            if count <= 0:
                continue
            parts.append(rollout(env, actor_for(snap), count, rng, seed + 10_000 * (j + 1),
                                 desc=f"{env}-replay {snap['step']}", quiet=quiet))
        data = concat(parts)
        attrs["replay_rebuilt"] = ("rebuilt by rolling out the SAC run's saved snapshots in the proportions "
                                   "its replay buffer received them, not the buffer itself")
    else:  # noisy kinds: BRAC's dcfg_* mixture, its three parts collected one after the other
        base, unclipped = noisy_kind(kind), kind in UNCLIPPED_KINDS
        eps = {"eps-1": 0.1, "eps-3": 0.3}.get(base, 0.0)
        gauss = {"gauss-1": 0.1, "gauss-3": 0.3}.get(base, 0.0)
        pi_p = actor_for("noisy")
        mix = "none" if base == "pure" else noisy_mix
        n_random, n_pure = (int(n * f) for f in NOISY_MIX[mix][:2])  # BRAC's get_sample_counts rounding
        plan = [("uniform random", None, n_random, {}), ("pi_p", pi_p, n_pure, {}),
                ("noisy pi_p", pi_p, n - n_random - n_pure, {"eps": eps, "gauss": gauss})]
        parts, by_part = [], {}
        for j, (name, actor, count, noise) in enumerate(p for p in plan if p[2] > 0):
            part = rollout(env, actor, count, rng, seed + 1_000_000 * j, desc=f"{env}-{kind} {name}", quiet=quiet,
                           unclipped=unclipped, **noise)
            parts.append(part)
            r = complete_episode_returns(part)
            by_part[name] = {"transitions": count, "episodes": len(r), "return_mean": float(np.mean(r)),
                             "return_std": float(np.std(r))}
        data = concat(parts)
        attrs |= {"eps": eps, "gauss_std": gauss, "noisy_mix": mix,
                  "mix_fractions": "uniform random {}, pi_p {}, noisy pi_p {}".format(*NOISY_MIX[mix]),
                  "returns_by_part": json.dumps(by_part)}

    if kind in UNCLIPPED_KINDS:  # rows hold mjrl's recorded sample, applied clipped; without it, the applied action
        attrs["actions_recorded"] = "unclipped"
    rets = complete_episode_returns(data)
    attrs |= {"behaviour_policy": ";".join(policies) or ("waypoint controller" if kind in MAZE_KINDS else "uniform random"),
              "n_transitions": len(data["rewards"]), "n_episodes": int((data["terminals"] | data["timeouts"]).sum()),
              "behaviour_return_mean": float(np.mean(rets)), "behaviour_return_std": float(np.std(rets)),
              "behaviour_normalized_score": float(normalized_score(env, np.mean(rets))),
              "ref_min_score": ENVS[env][1], "ref_max_score": ENVS[env][2]}
    if kind == "crossing":  # the return is the success indicator; the tasks' references are 0 and 1
        attrs["behaviour_normalized_score"] = 100.0 * float(np.mean(rets))
    path = Path(out) if out else default_path(env, kind, size, seed, noisy_mix)
    write_hdf5(path, data, attrs)
    return path


def stale_reason(path: str | Path, env: str, kind: str, noisy_mix: str = "brac") -> str | None:
    """Why the file at `path` differs from what `build(env, kind)` makes now (None: it is current).

    A file is stale when it holds another env or kind, was made by an older recipe of its kind, or was
    rolled out from behaviour policies that the manifest no longer ships (a retrained expert, say)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
    except OSError as e:
        return f"it is not a readable HDF5 file ({e})"
    if (attrs.get("env"), attrs.get("dataset")) != (env, kind):
        return f"it holds {attrs.get('env')}-{attrs.get('dataset')}, not {env}-{kind}"
    if int(attrs.get("recipe_version", 1)) != RECIPE_VERSION[kind]:
        return f"it was built by recipe {attrs.get('recipe_version', 1)} of '{kind}'; the builder is at {RECIPE_VERSION[kind]}"
    if kind in MAZE_KINDS:
        return None  # no behaviour-policy file: the controller is code, versioned by the recipe
    if noisy_kind(kind) in NOISY_KINDS[1:] and attrs.get("noisy_mix") != noisy_mix:
        return f"its noisy mix is '{attrs.get('noisy_mix')}', not '{noisy_mix}'"
    used = set(filter(None, str(attrs.get("behaviour_policy", "")).split(";"))) - {"uniform random"}
    man = load_manifest()["envs"].get(env, {})
    if kind == "medium-replay":
        shipped = {f"{e['file']}:{e['sha256']}" for e in man.get("replay", {}).get("snapshots", [])}
        if not used <= shipped:
            return "its replay snapshots are not the shipped ones"
        return None
    shipped = {f"{man[r]['file']}:{man[r]['sha256']}" for r in KIND_ROLES[kind] if r in man}
    if used != shipped:
        return f"it was rolled out from {sorted(used) or 'no policy'}, but the manifest now ships {sorted(shipped)}"
    return None


def write_hdf5(path: Path, data: dict, attrs: dict) -> None:
    """Atomic (temporary name, then rename) and byte-reproducible (no timestamps)."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # concurrent builders never share a temporary
    with h5py.File(tmp, "w", track_order=True) as f:
        for k, v in data.items():
            f.create_dataset(k, data=v, track_times=False)
        for k, v in attrs.items():
            f.attrs[k] = v
    tmp.replace(path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, help=f"one of {', '.join(ENVS)}")
    p.add_argument("--dataset", required=True, help="random, medium, medium-replay, medium-expert, expert, "
                                                     "pure, eps-1, eps-3, gauss-1, gauss-3 (each also as <kind>-unclipped); "
                                                     "PointMaze: maze2d, crossing")
    p.add_argument("--size", type=int, default=None, help="transitions (default 1M; medium-replay: the buffer's size; crossing: about this many, "
                                                           "default 300 episodes per task)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output file (default datasets/data/offrl-ENV-KIND-sSEED.hdf5)")
    p.add_argument("--noisy-mix", default="brac", choices=list(NOISY_MIX),
                   help="noisy kinds: BRAC's 20/40/40 mixture of uniform random, pi_p and noisy pi_p (brac), "
                        "or noisy pi_p alone (none)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--check", metavar="FILE", default=None,
                   help="build nothing: exit 0 if FILE is what this command would build now, else print why "
                        "not and exit 3")
    a = p.parse_args(argv)
    if a.check:
        check_env(a.env)
        check_kind(a.dataset, a.env)
        reason = stale_reason(a.check, a.env, a.dataset, a.noisy_mix)
        print(f"stale: {reason}" if reason else "current", flush=True)
        raise SystemExit(3 if reason else 0)
    if a.size is not None and a.size < 2:
        raise SystemExit("error: --size must be at least 2 transitions.")
    path = build(a.env, a.dataset, a.size, a.seed, a.out, a.quiet, a.noisy_mix)
    print(path, flush=True)


if __name__ == "__main__":
    main()
