"""Describe a dataset file: size, episodes, return statistics and metadata.

    python -m datasets.info datasets/data/offrl-hopper-medium-s0.hdf5
    python -m datasets.info --minari-id mujoco/hopper/medium-v0
    python -m datasets.info --manifest        # the shipped behaviour policies as a markdown table
    python -m datasets.info --table FILE ...  # built files as the README's markdown table
    python -m datasets.info --plot-policies datasets/policies/sac_curves.png  # SAC curves, shipped roles marked
    python -m datasets.info --plot FILE [--out PNG]  # a PointMaze file's demonstrations over its maze
    python -m datasets.info FILE --at-least 50  # how many complete episodes score 50 or more (normalized)
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .envs import ENVS, check_env, make_env, normalized_score
from .load import load_hdf5, load_minari


def describe(data: dict) -> dict:
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    starts = np.r_[0, ends[:-1] + 1]
    rets = np.add.reduceat(data["rewards"].astype(np.float64), starts) if len(ends) else np.array([data["rewards"].sum()])
    lens = ends - starts + 1 if len(ends) else np.array([len(data["rewards"])])
    return {"transitions": len(data["rewards"]), "episodes": int(len(ends)),
            "terminals": int(data["terminals"].sum()), "timeouts": int(data["timeouts"].sum()),
            "obs_dim": data["observations"].shape[1], "act_dim": data["actions"].shape[1],
            "episode_return": {"mean": float(rets.mean()), "std": float(rets.std()), "min": float(rets.min()),
                               "max": float(rets.max())},
            "episode_length": {"mean": float(lens.mean()), "min": int(lens.min()), "max": int(lens.max())},
            "reward": {"mean": float(data["rewards"].mean()), "std": float(data["rewards"].std())},
            "action_range": [float(data["actions"].min()), float(data["actions"].max())]}


def episodes_at_least(data: dict, env: str, score: float, max_episode_steps: int) -> dict:
    """The complete episodes whose normalized return is at least `score`: how many, and what share of the
    complete episodes' transitions they hold; with the best one's normalized return. Complete as in the
    scripts' reward range: ended by a terminal or by a timeout at the env's time limit (one row less in an
    original D4RL file, whose loader drops each timeout step); a timeout before the limit is a cut of the data."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    lengths = ends - np.r_[0, ends[:-1] + 1] + 1
    full_length = max_episode_steps - bool(data["attrs"].get("timeout_step_dropped", False))
    complete = data["terminals"][ends] | (lengths >= full_length)
    if not complete.any():
        raise SystemExit(f"error: --at-least found no complete episode (none ends in a terminal or runs the "
                         f"{max_episode_steps}-step time limit).")
    cumulative = np.r_[0.0, np.cumsum(data["rewards"], dtype=np.float64)]
    returns = normalized_score(env, cumulative[ends + 1] - cumulative[ends - lengths + 1])[complete]
    lengths, good = lengths[complete], returns >= score
    return {"score": float(score), "episodes": int(len(returns)), "at_least": int(good.sum()),
            "transitions": int(lengths.sum()), "transitions_at_least": int(lengths[good].sum()),
            "best": float(returns.max())}


def manifest_table() -> str:
    import json

    from .envs import POLICY_DIR

    man = json.loads((POLICY_DIR / "manifest.json").read_text())
    rows = ["| env | role | SAC env steps | return (stochastic policy) | episodes | normalized |", "|---|---|---|---|---|---|"]
    for env, roles in man["envs"].items():
        for role in ("medium", "expert", "noisy"):
            if role in roles:
                r = roles[role]
                rows.append(f"| {env} | {role} | {r['step']:,} | {r['return_mean']:.1f} ± {r['return_std']:.1f} | "
                            f"{r.get('episodes', 10)} | {r['normalized_score']:.1f} |")
        if "replay" in roles:
            rp = roles["replay"]
            rows.append(f"| {env} | replay | {len(rp['snapshots'])} snapshots, 0 to {rp['medium_step']:,} | | | |")
    return "\n".join(rows)


def dataset_table(files: list[str]) -> str:
    """One markdown row per built file: size, episodes, episode return and its normalized score, and for
    the noisy kinds' mixtures the mean episode return of each part (uniform random / pi_p / noisy pi_p)."""
    import json

    from .envs import normalized_score

    rows = ["| env | kind | transitions | episodes | episode return | normalized | parts: random / π_p / noisy π_p |",
            "|---|---|---|---|---|---|---|"]
    for f in files:
        data = load_hdf5(f)
        a, d = data["attrs"], describe(data)
        parts = json.loads(a["returns_by_part"]) if "returns_by_part" in a else {}
        mix = " / ".join(f"{parts[k]['return_mean']:.1f}" if k in parts else "–"
                         for k in ("uniform random", "pi_p", "noisy pi_p")) if len(parts) > 1 else ""
        mean, std = float(a["behaviour_return_mean"]), float(a["behaviour_return_std"])
        rows.append(f"| {a['env']} | {a['dataset']} | {d['transitions']:,} | {d['episodes']:,} | {mean:.1f} ± {std:.1f} "
                    f"| {float(normalized_score(str(a['env']), mean)):.1f} | {mix} |")
    return "\n".join(rows)


def plot_policies(out: str) -> None:
    """Each env's SAC evaluation curve (mean ± std of 10 stochastic episodes per snapshot, normalized)
    from the shipped `sac_log.jsonl`, with the snapshots shipped as medium / expert / noisy marked."""
    import json

    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .envs import POLICY_DIR, normalized_score

    man = json.loads((POLICY_DIR / "manifest.json").read_text())["envs"]
    envs = [e for e in man if (POLICY_DIR / e / "sac_log.jsonl").exists()]
    fig, axes = plt.subplots(1, len(envs), figsize=(4 * len(envs), 3.2), squeeze=False)
    for ax, env in zip(axes[0], envs):
        log = [json.loads(l) for l in (POLICY_DIR / env / "sac_log.jsonl").read_text().splitlines()]
        step = np.array([r["step"] for r in log])
        mean = np.array([r["normalized"] for r in log])
        std = np.array([normalized_score(env, r["return_mean"] + r["return_std"]) for r in log]) - mean
        ax.plot(step, mean, color="0.3", lw=1)
        ax.fill_between(step, mean - std, mean + std, color="0.3", alpha=0.15, lw=0)
        for role, colour in (("medium", "tab:blue"), ("expert", "tab:red"), ("noisy", "tab:green")):
            if role in man[env]:
                r = man[env][role]
                ax.scatter([r["step"]], [r["normalized_score"]], color=colour, zorder=3,
                           label=f"{role} ({r['normalized_score']:.1f})")
        ax.set_title(f"{env} (SAC)")
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[0][0].set_ylabel("normalized score")
    fig.tight_layout()
    tmp = f"{out}.tmp.png"
    fig.savefig(tmp, dpi=110)
    Path(tmp).replace(out)
    print(out)


def plot_maze_data(file: str, out: str | None = None, max_episodes: int = 60) -> str:
    """A PointMaze dataset drawn over its maze: the walls, up to `max_episodes` episodes per task (crossing:
    task A blue, task B orange) or of the stream (maze2d), and the crossing tasks' start (o) and goal (*)
    cells, the held-out pair named in the title. Saves FILE's name with .png unless `out` is given."""
    import h5py
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .maze import CROSSING_TASKS, Maze, make_maze_env

    with h5py.File(file, "r") as f:
        env, kind = str(f.attrs["env"]), str(f.attrs["dataset"])
        xy, ends = f["observations"][:, :2], f["terminals"][:] | f["timeouts"][:]
        task = f["infos/task"][:] if "infos/task" in f else np.zeros(len(ends), np.int8)
    e = make_maze_env(env)
    maze = Maze.of_env(e)
    e.close()
    w, h = maze.cols * maze.scaling / 2, maze.rows * maze.scaling / 2
    fig, ax = plt.subplots(figsize=(5, 5 * maze.rows / maze.cols))
    ax.imshow(maze.walls, cmap="Greys", vmin=0, vmax=1.5, extent=(-w, w, -h, h))
    starts = np.r_[0, np.flatnonzero(ends)[:-1] + 1]
    stops = np.flatnonzero(ends) + 1
    colours = ("tab:blue", "tab:orange")
    drawn = {}
    for a, b in zip(starts, stops):
        t = int(task[a])
        if drawn.get(t, 0) >= max_episodes:
            continue
        drawn[t] = drawn.get(t, 0) + 1
        ax.plot(xy[a:b, 0], xy[a:b, 1], color=colours[t % 2], lw=0.5, alpha=0.35)
    title = f"{env} {kind}: {sum(drawn.values())} of {len(stops)} episodes"
    if kind == "crossing":
        for t, (name, (start, goal)) in enumerate(CROSSING_TASKS[env].items()):
            for cell, marker in ((start, "o"), (goal, "*")):
                x, y = maze.center(cell)
                ax.plot(x, y, marker, color=colours[t], ms=14, mec="k")
            ax.plot([], [], color=colours[t], label=f"task {name}: {start} -> {goal}")
        (sa, _), (_, gb) = CROSSING_TASKS[env]["A"], CROSSING_TASKS[env]["B"]
        title += f"\nheld out: {sa} -> {gb}"
        ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([]), ax.set_yticks([])
    out = out or str(Path(file).with_suffix(".png"))
    tmp = f"{out}.tmp.png"
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    Path(tmp).replace(out)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", nargs="?")
    p.add_argument("--minari-id")
    p.add_argument("--manifest", action="store_true", help="print the shipped policies as a markdown table")
    p.add_argument("--table", nargs="+", metavar="FILE", help="print these built files as a markdown table")
    p.add_argument("--plot-policies", metavar="PNG", help="plot the SAC runs' curves with the shipped roles")
    p.add_argument("--plot", metavar="FILE", help="draw a PointMaze dataset over its maze (a PNG beside FILE)")
    p.add_argument("--out", metavar="PNG", help="with --plot: where to save the PNG")
    p.add_argument("--at-least", type=float, metavar="SCORE",
                   help="also count the complete episodes whose normalized return is at least SCORE")
    p.add_argument("--env", help="with --at-least: the env whose reference scores normalize returns (default: "
                                 "the file's 'env' attribute; needed for D4RL and Minari files)")
    a = p.parse_args(argv)
    if a.plot:
        print(plot_maze_data(a.plot, a.out))
        return
    if a.plot_policies:
        plot_policies(a.plot_policies)
        return
    if a.manifest:
        print(manifest_table())
        return
    if a.table:
        print(dataset_table(a.table))
        return
    if not (a.file or a.minari_id):
        p.error("give a FILE or --minari-id")
    if a.env is not None:
        check_env(a.env)
    data = load_minari(a.minari_id) if a.minari_id else load_hdf5(a.file)
    env = a.env or str(data["attrs"].get("env", ""))
    if a.at_least is not None and env not in ENVS:
        raise SystemExit(f"error: --at-least normalizes returns by an env's reference scores, and "
                         f"{a.file or a.minari_id} names no env of this project (no 'env' attribute, as in D4RL and "
                         f"Minari files). Pass --env, one of: {', '.join(ENVS)}.")
    d = describe(data)
    print(f"{a.file or a.minari_id}")
    print(f"  transitions {d['transitions']:,}  episodes {d['episodes']:,}  (terminals {d['terminals']:,}, "
          f"timeouts {d['timeouts']:,})  obs {d['obs_dim']}  act {d['act_dim']}")
    r, l = d["episode_return"], d["episode_length"]
    print(f"  episode return {r['mean']:.1f} ± {r['std']:.1f}  [min {r['min']:.1f}, max {r['max']:.1f}]")
    print(f"  episode length {l['mean']:.1f}  [min {l['min']}, max {l['max']}]")
    print(f"  reward {d['reward']['mean']:.3f} ± {d['reward']['std']:.3f}  actions in "
          f"[{d['action_range'][0]:.3f}, {d['action_range'][1]:.3f}]")
    for k, v in data["attrs"].items():
        print(f"  {k}: {v.item() if hasattr(v, 'item') else v}")
    if a.at_least is not None:
        env_made = make_env(env)
        e = episodes_at_least(data, env, a.at_least, env_made.spec.max_episode_steps)
        env_made.close()
        share = 100 * e["transitions_at_least"] / e["transitions"]
        print(f"  complete episodes scoring >= {e['score']:g} (normalized): {e['at_least']:,} of {e['episodes']:,}, "
              f"holding {e['transitions_at_least']:,} of their {e['transitions']:,} transitions ({share:.1f}%); "
              f"best {e['best']:.1f}")


if __name__ == "__main__":
    main()
