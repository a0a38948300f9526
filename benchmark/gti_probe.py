"""What GTI's networks do where the crossing tasks share the corridor: the planner's samples, and how goal-
conditioned BC uses its goal.

Each network is trained alone on the built `crossing` file as gti.py's stage 1 trains it (its batches, steps and
Adam). The region probed: states arriving in the corridor's exit cell (2, 2) of pointmaze-medium from the south,
before its centre (y in [1.2, 1.35), vy > 0), where A will turn west and B go on north. First, how well a 5-NN
classifier fitted on half of the episodes names the task there from the state and from the state H steps ahead
(the planner's target). Then the planner, once per configuration: the script's default (reconstruction error in
data stds, KL weight 0.01) and robomimic's (raw error, KL weight 1). Each of its subgoals at those states is named
after its 5 nearest data futures there (distances in data stds), or "neither" when it is farther from all of them
than 99% of the data's futures are from those of other episodes: the shares of A, B and neither, the share of
query states whose own samples hold both (each at least 10%), and, averaged over the last 500 batches, the
reconstruction error (in each configuration's own units), the KL and the KL per latent. Last, goal-conditioned BC
(the script's `gcbc`): its mean action in the exit cell and in task A's start cell (2, 6) with the goal set to G_A
and to G_B (each task's mean goal), beside the data's: whether it reads the goal where the tasks share states, and
what it does with a goal it never saw where they do not. It prints, and with --out writes as JSON, all of it.

    python -m benchmark.gti_probe --out benchmark/results/gti/probe.json   # ~6 min on one core
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
EXIT_CELL, EXIT_Y = (2, 2), (1.2, 1.35)  # pointmaze-medium crossing: the corridor's last cell, south of its centre
START_CELL = (2, 6)  # S_A: task A's start, which only A's demonstrations visit


def load_gti():
    if str(REPO / "algorithms") not in sys.path:
        sys.path.insert(0, str(REPO / "algorithms"))
    import gti

    return gti


def configs() -> dict:
    """The planner settings compared: the script's defaults and robomimic's."""
    args = load_gti().Args
    return {"default": {"kl_weight": args.kl_weight, "subgoal_scale": args.subgoal_scale},
            "robomimic": {"kl_weight": 1.0, "subgoal_scale": "none"}}


def train_planner(state, subgoal, kl_weight: float, scale, steps: int, hidden=None, lr: float | None = None,
                  seed: int = 0):
    """gti.py's planner (N(0, I) prior, its latent size) trained alone on rows (s_t, s_{t+H}) drawn at random in
    batches of the script's size, as stage 1 draws them; `scale`: the reconstruction's per-dimension divisor (None:
    1, robomimic); `hidden`, `lr`: the script's unless given. Returns (planner, (reconstruction, KL, KL per latent)
    averaged over the last 500 batches)."""
    import torch

    gti = load_gti()
    args = gti.Args
    torch.manual_seed(seed)
    planner = gti.SubgoalPlanner(state.shape[1], args.latent_dim, hidden or args.planner_hidden, "gaussian", 1)
    if scale is not None:
        planner.subgoal_scale.copy_(scale)
    optimizer = torch.optim.Adam(planner.parameters(), lr=lr or args.lr)
    tail = torch.zeros(2 + args.latent_dim)
    for step in range(steps):
        rows = torch.randint(0, len(state), (args.batch_size,))
        loss, reconstruction, kl, kl_per_dim = gti.planner_loss(planner, state[rows], subgoal[rows], kl_weight)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step >= steps - 500:
            tail += torch.cat([reconstruction.detach()[None], kl.detach()[None], kl_per_dim.detach()])
    tail = (tail / min(steps, 500)).tolist()
    return planner, (tail[0], tail[1], tail[2:])


def cell_index(data: dict) -> np.ndarray:
    """The maze cell (row, col) of every row's position."""
    from datasets import maze as mz

    env = mz.make_maze_env("pointmaze-medium")
    cells = mz.Maze.of_env(env).cell_of(data["observations"][:, :2])
    env.close()
    return cells


def exit_rows(data: dict) -> np.ndarray:
    """Rows arriving in the corridor's exit cell from the south, before its centre."""
    obs, at_exit = data["observations"], (cell_index(data) == EXIT_CELL).all(1)
    return np.flatnonzero(at_exit & (obs[:, 1] >= EXIT_Y[0]) & (obs[:, 1] < EXIT_Y[1]) & (obs[:, 3] > 0))


def futures(data: dict) -> np.ndarray:
    """s_{t+H} of every row (the planner's target), clipped at the episode's last state."""
    gti = load_gti()
    ends = data["terminals"] | data["timeouts"]
    rows = gti.subgoal_indices(np.arange(len(ends)), gti.Args.subgoal_horizon, gti.episode_last_rows(ends))
    return data["next_observations"][rows, :gti.STATE]


def in_data_stds(data: dict, x: np.ndarray) -> np.ndarray:
    return x / data["next_observations"][:, :load_gti().STATE].std(0)


def episode_of(data: dict) -> np.ndarray:
    return np.r_[0, np.cumsum(data["terminals"] | data["timeouts"])[:-1]]


def exit_separability(data: dict) -> dict:
    """5-NN accuracy naming the task at the exit rows from the state and from the state H steps ahead, fitted on
    the even episodes and scored on the odd ones (chance 50%)."""
    import torch

    rows, task, state = exit_rows(data), data["infos/task"], load_gti().STATE
    fit, score = (rows[episode_of(data)[rows] % 2 == k] for k in (0, 1))
    out = {}
    for name, x in (("state", data["observations"][:, :state]), ("future", futures(data))):
        x = torch.as_tensor(in_data_stds(data, x))
        nearest = torch.cdist(x[score], x[fit]).topk(5, largest=False).indices.numpy()
        out[name] = float(((task[fit][nearest].mean(1) > 0.5) == task[score]).mean())
    return out


def sample_shares(planner, data: dict, queries: int = 40, samples: int = 200, seed: int = 0) -> dict:
    """The planner's subgoals at `queries` exit-row states, `samples` each: the shares named A, B or neither, and
    the share of query states whose own samples are at least 10% A and 10% B."""
    import torch

    rows, task, state = exit_rows(data), data["infos/task"], load_gti().STATE
    target = torch.as_tensor(in_data_stds(data, futures(data)[rows]))
    episode = torch.as_tensor(episode_of(data)[rows])
    other_episodes = torch.cdist(target, target).masked_fill(episode[:, None] == episode[None], float("inf"))
    reach = float(np.quantile(other_episodes.min(1).values.numpy(), 0.99))
    picked = np.random.default_rng(seed).choice(rows, queries, replace=False)
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(seed)
        subgoals = planner.sample(torch.as_tensor(data["observations"][picked, :state]).repeat_interleave(samples, 0))
    distance = torch.cdist(torch.as_tensor(in_data_stds(data, subgoals.numpy())), target)
    named = (task[rows][distance.topk(5, largest=False).indices.numpy()].mean(1) > 0.5).astype(int)
    named[distance.min(1).values.numpy() > reach] = 2
    share = np.bincount(named, minlength=3) / len(named)
    per_query = np.stack([(named.reshape(queries, samples) == k).mean(1) for k in (0, 1)])
    return {"A": float(share[0]), "B": float(share[1]), "neither": float(share[2]),
            "queries_with_both": float((per_query >= 0.1).all(0).mean()), "query_rows": len(rows)}


def measure(data: dict, config: dict, steps: int = 20_000, seed: int = 0) -> dict:
    """The planner trained at `config` (kl_weight, subgoal_scale), its losses and its samples' shares."""
    import torch

    gti = load_gti()
    state, subgoal = torch.as_tensor(data["observations"][:, :gti.STATE]), torch.as_tensor(futures(data))
    std = torch.as_tensor(data["next_observations"][:, :gti.STATE]).std(0)
    scale = torch.where(std > 1e-6, std, 1.0) if config["subgoal_scale"] == "std" else None  # as gti.py sets it
    planner, (reconstruction, kl, kl_per_dim) = train_planner(state, subgoal, config["kl_weight"], scale, steps,
                                                              seed=seed)
    return config | {"steps": steps, "seed": seed, "reconstruction": reconstruction, "kl": kl,
                     "kl_per_dim": [round(v, 5) for v in kl_per_dim]} | sample_shares(planner, data, seed=seed)


def train_gcbc(data: dict, steps: int, seed: int = 0):
    """gti.py's goal-conditioned BC alone: pi(s, goal) on the rows of the episodes that reached their goal."""
    import torch

    gti = load_gti()
    torch.manual_seed(seed)
    ends = data["terminals"] | data["timeouts"]
    demos = gti.GoalData(data["observations"], data["actions"], data["next_observations"], ends, data["terminals"],
                         torch.device("cpu"), gti.Args.subgoal_horizon)
    policy = gti.TanhPolicy(gti.STATE + 2, data["actions"].shape[1], gti.Args.policy_hidden)
    optimizer = torch.optim.Adam(policy.parameters(), lr=gti.Args.lr)
    for _ in range(steps):
        state, goal, actions, _, _, reached = demos.sample(gti.Args.batch_size)
        loss = gti.action_mse(policy, actions, state, goal, mask=reached)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return policy


def goal_use(policy, data: dict) -> dict:
    """pi(s, G_A) and pi(s, G_B), mean over the rows of the exit cell and of A's start cell, beside the data's mean
    action there per task."""
    import torch

    obs, task, actions, state = data["observations"], data["infos/task"], data["actions"], load_gti().STATE
    goals = {t: torch.as_tensor(obs[task == label, state:state + 2].mean(0)) for label, t in enumerate("AB")}
    cells = cell_index(data)
    out = {}
    for name, rows in (("exit_cell", np.flatnonzero((cells == EXIT_CELL).all(1))),
                       ("start_cell_of_A", np.flatnonzero((task == 0) & (cells == START_CELL).all(1)))):
        record, states = {"rows": len(rows)}, torch.as_tensor(obs[rows, :state])
        with torch.no_grad():
            for t, goal in goals.items():
                mean_action = policy(states, goal.expand(len(rows), -1)).mean(0)
                record[f"policy_action_goal_{t}"] = [round(float(v), 3) for v in mean_action]
        for label, t in enumerate("AB"):
            if (task[rows] == label).any():
                mean_action = actions[rows][task[rows] == label].mean(0)
                record[f"data_action_task_{t}"] = [round(float(v), 3) for v in mean_action]
        out[name] = record
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="updates of each network (stage 1's 20k)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="write the results as JSON")
    args = parser.parse_args(argv)
    import torch

    gti = load_gti()
    torch.set_num_threads(1)
    path = gti.dataset_path(gti.Args(env="pointmaze-medium", dataset="crossing"))  # built first if missing
    with h5py.File(path) as f:
        data = {k: f[k][:] for k in ("observations", "actions", "next_observations", "terminals", "timeouts",
                                        "infos/task")}
        attrs = dict(f.attrs)
    results = {"exit_separability": exit_separability(data)}
    print("5-NN naming the task at the exit rows: from the state {state:.1%}, from the state H steps ahead "
          "{future:.1%}".format(**results["exit_separability"]), flush=True)
    for name, config in configs().items():
        results[name] = measure(data, config, args.steps, args.seed)
        r = results[name]
        print(f"{name} (KL weight {r['kl_weight']}, scale {r['subgoal_scale']}): subgoals at the exit cell A "
              f"{r['A']:.1%}, B {r['B']:.1%}, neither {r['neither']:.1%}, query states with both "
              f"{r['queries_with_both']:.0%}; KL {r['kl']:.4f}, reconstruction {r['reconstruction']:.4f}", flush=True)
    results["gcbc"] = goal_use(train_gcbc(data, args.steps, args.seed), data)
    for region, r in results["gcbc"].items():
        print(f"gcbc at {region} ({r['rows']} rows): " + ", ".join(f"{k} {v}" for k, v in r.items() if k != "rows"))
    if args.out:
        built = f"{attrs['env']} {attrs['dataset']} recipe {int(attrs['recipe_version'])}, seed {int(attrs['seed'])}"
        args.out.write_text(json.dumps({"data": built, "results": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
