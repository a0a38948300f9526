"""Where a MOReL policy ends its real episodes, and whether its models saw it coming.

Loads a morel.py checkpoint (the fitted ensemble and the policy at that iteration), runs the deterministic policy
in the real env as the script's evaluation does (same seeds, actions clipped to the env's bounds) and reports per
episode: the return, the length, how it ended (fell = terminated, or the time limit), the first step whose
(s, a) the models' disagreement would HALT, and the models' mean one-step error relative to the real state change.
Then each model alone from the episode's real start state, as a path of the pessimistic MDP: open loop (fed the
real episode's actions) and closed loop (the deterministic policy acting on the model's own state, the action fed
to the models as the planner feeds it, and once more clipped to the env's bounds as the env applies it): where the
path ends, at an unhealthy predicted state (step count, compare with the real length) or at a HALT (0-based step).

    python -m benchmark.morel_probe RUN/checkpoint.pt           # the run's config.json is read beside it
    python -m benchmark.morel_probe /tmp/it200.pt --config RUN/config.json   # a copy kept elsewhere
    python -m benchmark.morel_probe CHECKPOINT --disc   # also USAD's disc over the data and along each real path
    python -m benchmark.morel_probe RUN/dynamics.pt --config RUN/config.json --extrapolation [--levels 2,3,5]

With `--disc` it also computes the disc of every dataset (s, a) as the script does when it sets the threshold (the
same states, velocities scaled), and prints its distribution beside the disc along each real episode's path (at the
clipped action the env applies, not the unclipped one an unclipped planner feeds its models): whether a threshold
could tell the policy's real states from the data's. The data is what the run's config.json names, found as the
scripts find it (the built file under OFFRL_DATA_DIR, rebuilt first if stale), so probe with the run's data in place.
With `--extrapolation` (a checkpoint or a dynamics.pt: the fitted models alone suffice) it measures how the models
extrapolate past the action bounds, which an unclipped planner's Gaussian actions reach: on `--rows` dataset rows,
the data's actions (the one-step error against the real next state; on data recorded unclipped, also its rows with
an entry out of range, on which the models learned what the env's clipping does), the same rows' applied actions
with one random entry set to +-L for each of `--levels`, and, where the checkpoint holds a policy, its sampled
actions that leave the bounds; for each, the prediction change ||f(s, a) - f(s, clip(a))|| (mean over the models),
the models' disagreement, and the share of rows USAD would halt (above the threshold of the run's own rule).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def load_planner(checkpoint: Path, config: dict):
    """The morel module, the checkpoint's contents, its dynamics ensemble and the observation scale it was fit on
    (a planner checkpoint: its policy is in the contents)."""
    import torch

    saved = torch.load(checkpoint, weights_only=True, map_location="cpu")
    if "policy" not in saved or "fit_progress" in saved:
        raise SystemExit(f"error: {checkpoint} holds no planner state (written during the dynamics fit, or not morel.py's).")
    morel, model, scale, _ = load_models(checkpoint, config, saved)
    return morel, saved, model, scale


def probe(planner, config: dict, episodes: int) -> list[dict]:
    """`episodes` real episodes of the checkpoint's deterministic policy (`planner` from load_planner), each with
    the models' one-step error and USAD's disc along it, and the models' own paths from its start state."""
    import torch

    morel, saved, model, scale = planner
    env_name = config["env"]
    env = morel.make_env(env_name)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    policy = morel.GaussianMLPPolicy(obs_dim, act_dim, config["policy_hidden"], config["init_log_std"])
    policy.load_state_dict(saved["policy"])
    rows = []
    for i in range(episodes):
        obs, _ = env.reset(seed=10_000 + 1000 * config["seed"] + i)  # the script's evaluation seeds
        ret, length, first_halt, errors, fell, path_states, path_actions, discs = 0.0, 0, None, [], False, [], [], []
        while True:
            s = torch.as_tensor(obs, dtype=torch.float32) * scale
            with torch.no_grad():
                a = policy(s[None]).clamp(-1.0, 1.0)
                path_states.append(s)
                path_actions.append(a[0])
                pred, _ = model(s[None], a)
                discs.append(morel.disagreement(pred).item())
                if first_halt is None and discs[-1] > model.threshold.item():
                    first_halt = length
            obs, r, term, trunc, _ = env.step(a[0].numpy())
            s_next = torch.as_tensor(obs, dtype=torch.float32) * scale
            errors.append(((pred.mean(0)[0] - s_next).norm() / ((s_next - s).norm() + 1e-8)).item())
            ret, length = ret + r, length + 1
            if term or trunc:
                fell = bool(term)
                break
        v = config["velocity_scale"]
        ends, halts = model_paths(model, env_name, path_states[0], v, actions=torch.stack(path_actions))
        closed_ends, closed_halts = model_paths(model, env_name, path_states[0], v, policy=policy,
                                                horizon=config["horizon"], clip=config.get("clip_model_actions", False))
        clipped_ends, clipped_halts = model_paths(model, env_name, path_states[0], v, policy=policy,
                                                  horizon=config["horizon"], clip=True)
        rows.append({"iteration": saved["step"], "return": ret, "length": length,
                     "ended": "fell" if fell else "time limit",
                     "first_halt_step": first_halt, "relative_model_error": float(np.mean(errors)),
                     "open_loop_end": ends, "open_loop_halt": halts, "closed_loop_end": closed_ends,
                     "closed_loop_halt": closed_halts, "closed_loop_clipped_end": clipped_ends,
                     "closed_loop_clipped_halt": clipped_halts, "disc": discs})
    env.close()
    return rows


def data_disagreement(planner, config: dict) -> dict:
    """USAD's disc over every (s, a) of the run's dataset, computed as morel.py does before it sets the threshold:
    the threshold the checkpoint holds, the distribution's mean, std, quantiles and max, and the values themselves."""
    import argparse

    import torch

    morel, _, model, scale = planner
    data = morel.load_data(argparse.Namespace(**config), keep_unclipped_actions=True)
    obs = torch.as_tensor(data["observations"], dtype=torch.float32) * scale
    actions = torch.as_tensor(data["actions"], dtype=torch.float32)
    with torch.no_grad():
        disc = torch.cat([morel.disagreement(model(o, a)[0]) for o, a in zip(obs.split(8192), actions.split(8192))])
    q50, q90, q99, q999 = np.quantile(disc.numpy(), [0.5, 0.9, 0.99, 0.999])
    return {"threshold": model.threshold.item(), "mean": disc.mean().item(), "std": disc.std().item(),
            "q50": q50, "q90": q90, "q99": q99, "q999": q999, "max": disc.max().item(), "values": disc}


def disc_table(data_disc: dict, rows: list[dict]) -> list[str]:
    """Markdown: the data's disc distribution, then the disc along each real episode."""
    d = data_disc
    lines = [f"USAD threshold {d['threshold']:.4f}; disc over the data: mean {d['mean']:.4f}, std {d['std']:.4f}, "
             f"median {d['q50']:.4f}, q90 {d['q90']:.4f}, q99 {d['q99']:.4f}, q99.9 {d['q999']:.4f}, max {d['max']:.4f}",
             "",
             "| episode | length | disc on the real path: median | q90 | max (at step) | last 50 steps: median | max | "
             "steps above the data's mean + std (first) | steps above the data's max |",
             "|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        v = np.asarray(r["disc"])
        above = np.flatnonzero(v > d["mean"] + d["std"])
        lines.append(f"| {i} | {r['length']} | {np.median(v):.4f} | {np.quantile(v, 0.9):.4f} | {v.max():.4f} "
                     f"({int(v.argmax())}) | {np.median(v[-50:]):.4f} | {v[-50:].max():.4f} | {len(above)} "
                     f"({above[0] if len(above) else 'none'}) | {int((v > d['max']).sum())} |")
    return lines


def model_paths(model, env_name: str, start, velocity_scale: float, actions=None, policy=None, horizon: int = 1000,
                clip: bool = False) -> tuple[list, list]:
    """Each model on its own from the real start state, as a path of the pessimistic MDP: fed either `actions`, the
    real episode's (open loop), or the deterministic `policy`'s action on the model's own state (closed loop: the
    planner's paths without the sampling noise; actions and states clamped to +-100 as the planner does, and the
    action clipped to the env's bounds only with `clip`, as --clip-model-actions). A path ends at the first step
    whose (s, a) the models disagree on beyond the threshold (HALT) or whose predicted state is unhealthy. Returns,
    per model, the step count at which it ended unhealthy (comparable to the real episode's length) and the 0-based
    step at which it halted; None for what did not end it (both None: it ran the whole horizon)."""
    import torch

    sys.path.insert(0, str(REPO / "algorithms"))
    import morel

    if (actions is None) == (policy is None):
        raise ValueError("model_paths needs exactly one of actions (open loop) and policy (closed loop)")
    n = model.n
    chain, ends, halts, alive = start.expand(n, -1).clone(), [None] * n, [None] * n, [True] * n
    with torch.no_grad():
        for t in range(len(actions) if actions is not None else horizon):
            a = actions[t].expand(n, -1) if actions is not None else policy(chain).clamp(-100.0, 100.0)
            pred, _ = model(chain, a.clamp(-1.0, 1.0) if clip else a)  # every model on every chain's state
            disc, chain = morel.disagreement(pred), pred[torch.arange(n), torch.arange(n)].clamp(-100.0, 100.0)
            unhealthy = morel.known_termination(env_name, chain, velocity_scale)
            for i in range(n):
                if alive[i] and disc[i] > model.threshold:
                    halts[i] = t
                if alive[i] and unhealthy[i]:
                    ends[i] = t + 1
                alive[i] = alive[i] and halts[i] is None and ends[i] is None
            if not any(alive):
                break
    return ends, halts


def load_models(path: Path, config: dict, saved: dict | None = None):
    """The morel module, the fitted ensemble of a checkpoint or dynamics.pt (`saved`: its contents, if already
    read), the observation scale it was fit on, and the policy where the file holds one (else None)."""
    import torch

    sys.path.insert(0, str(REPO / "algorithms"))
    import morel

    saved = saved if saved is not None else torch.load(path, weights_only=True, map_location="cpu")
    if "dynamics" not in saved or "fit_progress" in saved:
        raise SystemExit(f"error: {path} holds no finished dynamics fit (morel.py's dynamics.pt, or a checkpoint "
                         "written after the fit).")
    env = morel.make_env(config["env"])
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    model = morel.DynamicsEnsemble(obs_dim, act_dim, config["n_models"], config["model_hidden"], config["learn_reward"])
    model.load_state_dict(saved["dynamics"])
    scale = torch.ones(obs_dim)
    scale[morel.N_POSITIONS[config["env"]]:] = config["velocity_scale"]
    policy = None
    if "policy" in saved:
        policy = morel.GaussianMLPPolicy(obs_dim, act_dim, config["policy_hidden"], config["init_log_std"])
        policy.load_state_dict(saved["policy"])
    return morel, model, scale, policy


def one_entry_out_of_range(actions, level: float, generator):
    """The actions with one random entry per row set to +level or -level (random sign)."""
    import torch

    rows = torch.arange(len(actions))
    entry = torch.randint(0, actions.shape[1], (len(actions),), generator=generator)
    sign = torch.randint(0, 2, (len(actions),), generator=generator) * 2.0 - 1.0
    out = actions.clone()
    out[rows, entry] = sign * level
    return out


def extrapolation_rows(model, obs, actions, next_obs, threshold: float, levels=(2.0, 3.0, 5.0), policy=None,
                       seed: int = 0) -> list[dict]:
    """For the data's actions (and, where some are out of range, those rows alone), each level's one-entry-out-of-
    range actions (set on the clipped data actions) and the policy's out-of-range samples: the median prediction
    change ||f(s, a) - f(s, clip(a))|| (mean over the models), the median disagreement (USAD's), the share of rows
    above `threshold`, and for the data's own actions the median one-step error ||f(s, a) - s'||.
    `model(obs, actions)` returns (n, B, D) next states first."""
    import torch

    sys.path.insert(0, str(REPO / "algorithms"))
    import morel

    generator = torch.Generator().manual_seed(seed)
    outside = (actions.abs() > 1.0).any(-1)  # only data recorded unclipped (the *-unclipped kinds) has such rows
    if outside.any():  # the models trained on these: did they learn that the env clips?
        cases = [("data, as recorded", obs, actions, next_obs),
                 (f"data rows with an entry out of range ({int(outside.sum())} of {len(obs)})", obs[outside],
                  actions[outside], next_obs[outside])]
    else:
        cases = [("data (in range)", obs, actions, next_obs)]
    in_range = actions.clamp(-1.0, 1.0)  # the levels move one entry of the applied action, so only it is out of range
    cases += [(f"one entry at +-{level:g}", obs, one_entry_out_of_range(in_range, level, generator), None)
              for level in levels]
    if policy is not None:
        with torch.no_grad():
            noise = torch.randn(actions.shape, generator=generator)
            sampled = policy(obs) + policy.log_std.exp() * noise  # the planner's Gaussian actions, unclipped
        out = (sampled.abs() > 1.0).any(-1)
        if out.any():
            cases.append((f"the policy's samples out of range ({int(out.sum())} of {len(obs)})", obs[out], sampled[out],
                          None))
    rows = []
    with torch.no_grad():
        for name, s, a, s_next in cases:
            pred = model(s, a)[0]
            change = (pred - model(s, a.clamp(-1.0, 1.0))[0]).norm(dim=-1).mean(0)
            disc = morel.disagreement(pred)
            row = {"actions": name, "rows": len(s), "change": change.median().item(), "disc": disc.median().item(),
                   "halted": (disc > threshold).float().mean().item()}
            if s_next is not None:
                row["error"] = (pred - s_next).norm(dim=-1).mean(0).median().item()
            rows.append(row)
    return rows


def extrapolation_report(path: Path, config: dict, n_rows: int, levels, data_path: Path | None = None):
    """extrapolation_rows on `n_rows` evenly spaced rows of the run's data (or of `data_path`), velocities scaled as
    the run scaled them, at the run's USAD threshold: the one saved with the models, else the one the run's rule
    sets from the disagreement on every row of its data (always so for a re-plan's config, --dynamics-from, whose
    rule may differ from the fitting run's). Returns the rows and the threshold."""
    import argparse

    import torch

    morel, model, scale, policy = load_models(path, config)
    data = (morel.load_hdf5(data_path) if data_path
            else morel.load_data(argparse.Namespace(**config), keep_unclipped_actions=True))
    obs = torch.as_tensor(data["observations"], dtype=torch.float32) * scale
    actions = torch.as_tensor(data["actions"], dtype=torch.float32)
    next_obs = torch.as_tensor(data["next_observations"], dtype=torch.float32) * scale
    threshold = model.threshold.item()
    if not math.isfinite(threshold) or config.get("dynamics_from"):  # a re-plan sets its own from the same models
        with torch.no_grad():
            disc = torch.cat([morel.disagreement(model(o, a)[0]) for o, a in zip(obs.split(8192), actions.split(8192))])
        threshold = morel.threshold_from(disc, config.get("threshold_rule", "code"), config["pessimism_coef"],
                                         config.get("beta", 1.0)).item()
    rows = torch.linspace(0, len(obs) - 1, min(n_rows, len(obs))).long()
    return extrapolation_rows(model, obs[rows], actions[rows], next_obs[rows], threshold, levels, policy), threshold


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--config", type=Path, help="the run's config.json (default: beside the checkpoint)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--disc", action="store_true", help="also USAD's disc over the run's dataset and along each real path")
    p.add_argument("--extrapolation", action="store_true",
                   help="only: how the models extrapolate past the action bounds (a dynamics.pt suffices)")
    p.add_argument("--levels", default="2,3,5", help="--extrapolation: the out-of-range values of one action entry")
    p.add_argument("--rows", type=int, default=5000, help="--extrapolation: dataset rows measured")
    p.add_argument("--data", type=Path, help="--extrapolation: rows of this HDF5 file instead of the run's data")
    a = p.parse_args(argv)
    config_path = a.config or a.checkpoint.with_name("config.json")
    if not config_path.exists():
        raise SystemExit(f"error: no config.json at {config_path}; pass the run's with --config.")
    config = json.loads(config_path.read_text())
    if a.extrapolation:
        levels = [float(v) for v in a.levels.split(",")]
        rows, threshold = extrapolation_report(a.checkpoint, config, a.rows, levels, a.data)
        print(f"{a.checkpoint}: USAD threshold {threshold:.4f} ({config.get('threshold_rule', 'code')} rule, pessimism "
              f"{config['pessimism_coef']:g}); medians over {a.data or 'the run data'}'s rows")
        print("| actions | rows | one-step error | prediction change vs clipped | disagreement | share halted |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            error = f"{r['error']:.4f}" if "error" in r else ""
            print(f"| {r['actions']} | {r['rows']} | {error} | {r['change']:.4f} | {r['disc']:.4f} | {r['halted']:.1%} |")
        return rows, threshold
    planner = load_planner(a.checkpoint, config)
    rows = probe(planner, config, a.episodes)
    print(f"{a.checkpoint}: the policy at iteration {rows[0]['iteration'] if rows else '?'}")
    lines = ["| episode | return | length | ended | first step USAD halts | model error (relative) | open loop: each "
             "model's path ends unhealthy at | open loop: halts at | closed loop: ends at | closed loop: halts at | "
             "closed loop, actions clipped: ends at | closed loop, actions clipped: halts at |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    steps = lambda v: ", ".join("never" if x is None else str(x) for x in v)
    for i, r in enumerate(rows):
        halt = "never" if r["first_halt_step"] is None else r["first_halt_step"]
        lines.append(f"| {i} | {r['return']:.0f} | {r['length']} | {r['ended']} | {halt} | {r['relative_model_error']:.3f} | "
                     f"{steps(r['open_loop_end'])} | {steps(r['open_loop_halt'])} | {steps(r['closed_loop_end'])} | "
                     f"{steps(r['closed_loop_halt'])} | {steps(r['closed_loop_clipped_end'])} | "
                     f"{steps(r['closed_loop_clipped_halt'])} |")
    print("\n".join(lines))
    if a.disc:
        data_disc = data_disagreement(planner, config)
        print()
        print("\n".join(disc_table(data_disc, rows)))
        return rows, data_disc
    return rows


if __name__ == "__main__":
    main()
