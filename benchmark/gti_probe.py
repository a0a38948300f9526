"""What GTI's networks do where the crossing tasks share the corridor: the planner's samples, and how goal-
conditioned BC uses its goal.

Each network is trained alone on the built `crossing` file as gti.py's stage 1 trains it (its batches, steps and
Adam). The planner, once per configuration: the script's default (reconstruction error in data stds, KL weight
0.01) and robomimic's (raw error, KL weight 1). Its subgoals are drawn at states arriving in the corridor's exit
cell (2, 2) of pointmaze-medium from the south, before its centre (y in [1.2, 1.35), vy > 0): there the two tasks'
states are alike and their states H steps ahead are not (A turns west, B goes on north). Each subgoal is named
after its 5 nearest data futures of those rows, or "neither" when it is farther from all of them than 99% of the
data's own futures (one half of the episodes) are from the other half's: the shares of A, B and neither, beside
the final reconstruction error, KL and KL per latent. Goal-conditioned BC (the script's `gcbc`): its mean action in
the exit cell (where A turns west and B goes on north) and in task A's start cell (2, 6), with the goal set to G_A
and to G_B (each task's mean goal), beside the data's: whether it reads the goal where the tasks share states, and
what it does with a goal it never saw there where they do not. It prints, and with --out writes as JSON, all of it.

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


def train_planner(state, subgoal, kl_weight: float, scale, steps: int, hidden=(300, 400), lr: float = 1e-4,
                  seed: int = 0, batch_size: int = 100):
    """gti.py's planner (N(0, I) prior, latent 16) trained alone on rows (s_t, s_{t+H}) drawn at random, as stage 1
    draws them; `scale`: the reconstruction's per-dimension divisor (None: 1, robomimic). Returns (planner, the
    last batch's (reconstruction, KL, KL per latent))."""
    import torch

    gti = load_gti()
    torch.manual_seed(seed)
    planner = gti.SubgoalPlanner(state.shape[1], 16, hidden, "gaussian", 1)
    if scale is not None:
        planner.subgoal_scale.copy_(scale)
    optimizer = torch.optim.Adam(planner.parameters(), lr=lr)
    for _ in range(steps):
        rows = torch.randint(0, len(state), (batch_size,))
        loss, reconstruction, kl, kl_per_dim = gti.planner_loss(planner, state[rows], subgoal[rows], kl_weight)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return planner, (reconstruction.item(), kl.item(), kl_per_dim.detach().tolist())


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


def futures(data: dict, horizon: int = 10) -> np.ndarray:
    """s_{t+H} of every row (the planner's target), clipped at the episode's last state."""
    gti = load_gti()
    ends = data["terminals"] | data["timeouts"]
    rows = gti.subgoal_indices(np.arange(len(ends)), horizon, gti.episode_last_rows(ends))
    return data["next_observations"][rows, :gti.STATE]


def sample_shares(planner, data: dict, queries: int = 40, samples: int = 200, seed: int = 0) -> dict:
    """The shares of the planner's subgoals at `queries` exit-cell states (`samples` each) named A, B or neither."""
    import torch

    rows, task = exit_rows(data), data["infos/task"]
    scale = data["next_observations"][:, :4].std(0)  # distances in data stds, whatever the planner was trained in
    target = torch.as_tensor(futures(data)[rows] / scale)
    ends = data["terminals"] | data["timeouts"]
    episode = np.r_[0, np.cumsum(ends)[:-1]][rows]
    halves = torch.cdist(target[episode % 2 == 1], target[episode % 2 == 0])
    reach = float(np.quantile(halves.min(1).values.numpy(), 0.99))
    picked = np.random.default_rng(seed).choice(rows, queries, replace=False)
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(seed)
        subgoals = planner.sample(torch.as_tensor(data["observations"][picked, :4]).repeat_interleave(samples, 0))
    distance = torch.cdist(subgoals / torch.as_tensor(scale), target)
    named = (task[rows][distance.topk(5, largest=False).indices.numpy()].mean(1) > 0.5).astype(int)
    named[distance.min(1).values.numpy() > reach] = 2
    share = np.bincount(named, minlength=3) / len(named)
    return {"A": float(share[0]), "B": float(share[1]), "neither": float(share[2]), "query_rows": len(rows)}


def measure(data: dict, config: dict, steps: int = 20_000, seed: int = 0) -> dict:
    import torch

    gti = load_gti()
    state, subgoal, next_state = (torch.as_tensor(x[:, :gti.STATE]) for x in
                                  (data["observations"], futures(data), data["next_observations"]))
    scale = next_state.std(0).clamp(min=1e-6) if config["subgoal_scale"] == "std" else None
    planner, (reconstruction, kl, kl_per_dim) = train_planner(state, subgoal, config["kl_weight"], scale, steps,
                                                              gti.Args.planner_hidden, gti.Args.lr, seed)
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

    obs, task, actions = data["observations"], data["infos/task"], data["actions"]
    goals = {t: obs[task == label, 4:6].mean(0) for label, t in enumerate("AB")}
    cells = cell_index(data)
    out = {}
    for name, rows in (("exit_cell", np.flatnonzero((cells == EXIT_CELL).all(1))),
                       ("start_cell_of_A", np.flatnonzero((task == 0) & (cells == START_CELL).all(1)))):
        record = {"rows": len(rows)}
        with torch.no_grad():
            for t, goal in goals.items():
                x = torch.as_tensor(np.c_[obs[rows, :4], np.broadcast_to(goal, (len(rows), 2))], dtype=torch.float32)
                record[f"policy_action_goal_{t}"] = [round(float(v), 3) for v in policy(x[:, :4], x[:, 4:]).mean(0)]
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
    results = {}
    for name, config in configs().items():
        results[name] = measure(data, config, args.steps, args.seed)
        r = results[name]
        print(f"{name} (KL weight {r['kl_weight']}, scale {r['subgoal_scale']}): subgoals at the exit cell A "
              f"{r['A']:.1%}, B {r['B']:.1%}, neither {r['neither']:.1%}; KL {r['kl']:.4f}, reconstruction "
              f"{r['reconstruction']:.4f}", flush=True)
    results["gcbc"] = goal_use(train_gcbc(data, args.steps, args.seed), data)
    for region, r in results["gcbc"].items():
        print(f"gcbc at {region} ({r['rows']} rows): " + ", ".join(f"{k} {v}" for k, v in r.items() if k != "rows"))
    if args.out:
        built = f"{attrs['env']} {attrs['dataset']} recipe {int(attrs['recipe_version'])}, seed {int(attrs['seed'])}"
        args.out.write_text(json.dumps({"data": built, "results": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
