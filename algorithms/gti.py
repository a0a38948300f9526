"""Generalization Through Imitation (GTI): compose demonstrations of two tasks where their paths cross.

Mandlekar, Xu, Martin-Martin, Savarese, Fei-Fei 2020, "Learning to Generalize Across Long-Horizon Tasks from Human
Demonstrations" (RSS), https://arxiv.org/abs/2003.06085. There is no official code; robomimic's HBC
(robomimic/algo/hbc.py, "largely based on GTI") is the nearest public reference and gives the defaults where the
paper is silent.

Idea: demonstrations of task A (S_A -> G_A) and task B (S_B -> G_B) whose paths cross. Stage 1 learns from all of
them, without task labels, a hierarchical policy: a conditional VAE planner that proposes the state H steps ahead,
g ~ p(g | s_t), and a low-level policy pi(a | s_t, g) that reaches it. Rolled out, it draws a fresh subgoal every H
steps, so at the crossing it may continue along either family: from S_A it sometimes ends at G_B, which no
demonstration shows. Stage 2 runs it from S_A, keeps the rollouts that end at G_B, and trains a goal-conditioned
policy on them and the demonstrations (each with the goal it reached), which then solves S_A -> G_B on purpose.
    stage 1:  min ||(D(s_t, z) - s_{t+H}) / sigma||^2 + beta KL(q(z | s_t, s_{t+H}) || p(z)),  z ~ q  (planner:
                                           error mean over dims in data stds sigma, KL summed over latents)
              min E ||pi(s_t, s_{t+H}) - a_t||^2                                            (subgoal BC)
    stage 2:  min E_{D_demo u D_rollouts(S_A -> G_B)} ||pi(s_t, goal) - a_t||^2               (goal BC)
Setting: PointMaze, kind `crossing` of datasets/maze.py: on pointmaze-medium task A runs from cell (2, 6) to (2, 1),
task B from (1, 5) to (1, 2), both along one corridor (2, 5) ... (2, 2) in the same direction; held out: (2, 6) -> (1, 2).
Episodes end within 0.45 of the goal (success, reward 1) or after 600 steps, so the return is the success, and a
task's normalised score is 100 * (success - random) / (controller - random), both measured on that task (TASK_REFS).
Defaults (robomimic HBC / GL / BC unless said): H 10, latent 16, planner MLPs 300-400 (ReLU), a deterministic
decoder, a fixed N(0, I) prior (`--prior gmm`: a learned state-conditioned mixture of 10, the multimodal prior the
paper credits, with robomimic's one-sample KL); the subgoal is the full state (x, y, vx, vy), clipped at the
episode's last state; the low-level policy is trained on s_{t+k}, the end of the H-step window its step falls in, k
uniform in 1..H (HBC's RNN sees one subgoal per window; `--policy-subgoal fixed`: s_{t+H}); Adam 1e-4, batch 100.
Departures:
  - the reconstruction error in data stds per subgoal dimension (raw, it weighs positions and velocities by their
    units) and beta = 0.01, so the KL leaves the latent room to carry which future follows a state (robomimic: raw
    error, beta 1, which its code says to tune per setting: `--subgoal-scale none --kl-weight 1`);
  - the low-level and goal-conditioned policies are deterministic tanh MLPs 400-400 (the width of HBC's LSTM); HBC's
    BC-RNN actor: `--low-level lstm` (a 2-layer LSTM 400 over H-step windows, then `--policy-hidden 1024 1024`);
  - 20k stage-1 and 10k stage-2 steps (`--total-steps`, `--stage2-steps`; robomimic trains 2000 epochs x 100);
  - stage 2 draws half of each batch from the kept rollouts (`--stage2-rollout-fraction`), lest they be drowned;
  - goal-conditioned training (gcbc, stage 2) uses only the episodes that reached their goal; stage 1 uses all;
  - `--prior gmm` learns its mixture weights and conditions on the state (robomimic's GMM prior: uniform weights, no
    state); log-variances are clamped to [-8, 30] everywhere (robomimic: inside its GMM KL only);
  - stage-1 rollouts use no action noise (the policy's stochasticity is the planner's);
  - the baseline `gcbc` (stage 2's network on the demonstrations alone) trains in the same run on stage 1's batches.
Outputs: `final_normalized_score` is stage 2's on the held-out task (stage 1's in earlier evaluations, so
`best_normalized_score` may be stage 1's); `train/kl_dim<i>`: each latent's KL (N(0, I) prior); the stage-2
rollouts run inside the first stage-2 update (their time is in `updates_per_s`). Results: benchmark/results/gti.md.
Data convention: actions and states only; no bootstrapping (episode ends only delimit subgoal windows).
Actions recorded unclipped (the `*-unclipped` kinds, mjrl's convention) are clipped to the action space on load.

    python algorithms/gti.py --env pointmaze-medium
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class Args:
    subgoal_horizon: int = 10
    """H: the planner proposes the state H steps ahead, and a rollout draws a new subgoal every H steps"""
    latent_dim: int = 16
    """planner cVAE latent size"""
    planner_hidden: tuple[int, ...] = (300, 400)
    """widths of the planner's encoder, decoder and (gmm) prior MLPs"""
    kl_weight: float = 0.01
    """weight of the KL term of the planner's ELBO (robomimic: 1.0)"""
    subgoal_scale: str = "std"
    """std: the reconstruction error of each subgoal dimension in units of the data's std of it; none: raw
    (robomimic)"""
    prior: str = "gaussian"
    """gaussian: a fixed N(0, I) (robomimic's default); gmm: a learned mixture p(z | s) of --prior-modes Gaussians"""
    prior_modes: int = 10
    """mixture components of --prior gmm"""
    low_level: str = "mlp"
    """the low-level policy: mlp (tanh MLP on (s_t, g)) or lstm (HBC's BC-RNN: a 2-layer LSTM 400 over each
    H-step window, then the --policy-hidden MLP)"""
    policy_subgoal: str = "window"
    """the low-level policy's training subgoal: window (s_{t+k}, k uniform in 1..H: the end of the H-step window,
    as a rollout that redraws every H steps presents it) or fixed (always s_{t+H})"""
    policy_hidden: tuple[int, ...] = (400, 400)
    """widths of the low-level policy and of the goal-conditioned policies (robomimic's BC actor: 1024 1024)"""
    lr: float = 1e-4
    """Adam learning rate of every network"""
    stage2_steps: int = 10_000
    """the last this many of --total-steps train the stage-2 policy; the ones before train stage 1 and gcbc"""
    stage2_rollouts: int = 200
    """stage-1 rollouts from S_A collected at the start of stage 2; those that reach G_B are kept"""
    stage2_rollout_fraction: float = 0.5
    """share of each stage-2 batch drawn from the kept rollouts (the rest from the demonstrations)"""
    plot: bool = True
    """save rollouts.png (every policy on every task, drawn over the maze) in the run directory at the end"""
    # common options: the same name and meaning in every script
    env: str | None = "pointmaze-medium"
    """a maze with crossing tasks: pointmaze-medium"""
    dataset: str = "crossing"
    """crossing (datasets/maze.py: the two demonstrated tasks)"""
    dataset_path: str | None = None
    """an HDF5 file in D4RL layout (ours or an original D4RL file) instead of the built dataset"""
    minari_id: str | None = None
    """a Minari dataset id, loaded locally from MINARI_DATASETS_PATH"""
    seed: int = 0
    """random seed (torch, numpy, evaluation episodes)"""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda"""
    total_steps: int = 30_000
    """gradient steps, stage 1 then stage 2 (--stage2-steps)"""
    batch_size: int = 100
    """minibatch size"""
    eval_every: int = 10_000
    """evaluate every this many steps (0: only at the end)"""
    eval_episodes: int = 50
    """episodes per policy and task in each evaluation (0: no evaluation at all)"""
    log_every: int = 1_000
    """write training losses every this many steps"""
    checkpoint_every: int = 10_000
    """write checkpoint.pt every this many steps, for --resume"""
    run_dir: str = "runs"
    """where run directories are created"""
    save_model: bool = False
    """keep checkpoint.pt (weights and optimiser state) at the end"""
    resume: bool = False
    """continue the latest unfinished run of the same algo, env, dataset and seed from its checkpoint"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""
    track: bool = False
    """log to Weights & Biases"""
    wandb_project: str = "offline-rl"
    """wandb project"""
    wandb_entity: str | None = None
    """wandb entity (user or team)"""


# The crossing tasks of datasets/maze.py (a test keeps the two equal): (start cell, goal cell) per task, and
# the success rate of the waypoint controller and of a uniform random policy on each (100 episodes, seed 0).
TASKS = {"pointmaze-medium": {"A": ((2, 6), (2, 1)), "B": ((1, 5), (1, 2)), "held_out": ((2, 6), (1, 2))}}
TASK_REFS = {"pointmaze-medium": {"A": (0.0, 1.0), "B": (0.01, 1.0),
                                  "held_out": (0.0, 1.0)}}
STATE = 4  # (x, y, vx, vy): what the planner and the low-level policy see; the data's last 2 dims are the goal


def mlp(d_in: int, hidden, d_out: int) -> nn.Sequential:
    """Linear-ReLU layers of the widths in `hidden`, then a linear output; PyTorch's default init."""
    layers, d = [], d_in
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, d_out))


class TanhPolicy(nn.Module):
    """Deterministic a = tanh(MLP(inputs)): the low-level pi(s, subgoal) and the goal-conditioned pi(s, goal)."""

    def __init__(self, d_in: int, act_dim: int, hidden):
        super().__init__()
        self.net = mlp(d_in, hidden, act_dim)

    def forward(self, *inputs):
        return torch.tanh(self.net(torch.cat(inputs, -1)))


class RecurrentSubgoalPolicy(nn.Module):
    """HBC's BC-RNN low-level policy (`--low-level lstm`): a 2-layer LSTM (400) over (s_t, g), then an MLP
    (--policy-hidden) and tanh; one subgoal per H-step window, the memory reset when a new one is drawn."""
    recurrent = True

    def __init__(self, d_in: int, act_dim: int, hidden, lstm_hidden: int = 400, layers: int = 2):
        super().__init__()
        self.lstm = nn.LSTM(d_in, lstm_hidden, layers, batch_first=True)
        self.head = mlp(lstm_hidden, hidden, act_dim)

    def forward(self, state, subgoal, memory=None):
        """state (B, T, S) and subgoal (B, S) -> actions (B, T, A), memory; T = 1 steps a rollout."""
        out, memory = self.lstm(torch.cat([state, subgoal.unsqueeze(1).expand_as(state)], -1), memory)
        return torch.tanh(self.head(out)), memory


class SubgoalPlanner(nn.Module):
    """The stage-1 planner: a conditional VAE over the subgoal g = s_{t+H} given the state s_t.
    encoder q(z | s, g) and (with --prior gmm) the prior p(z | s) output means and log-variances; the
    decoder g = D(s, z) is deterministic."""

    def __init__(self, state_dim: int, latent_dim: int, hidden, prior: str, modes: int):
        super().__init__()
        if prior not in ("gaussian", "gmm"):
            raise SystemExit(f"error: unknown --prior '{prior}'; choose gaussian or gmm.")
        self.latent_dim, self.prior, self.modes = latent_dim, prior, modes
        self.register_buffer("subgoal_scale", torch.ones(state_dim))  # per-dim divisor of the reconstruction error
        self.encoder = mlp(2 * state_dim, hidden, 2 * latent_dim)
        self.decoder = mlp(state_dim + latent_dim, hidden, state_dim)
        if prior == "gmm":  # K means, K log-variances and K mixture logits per state
            self.prior_net = mlp(state_dim, hidden, modes * (2 * latent_dim + 1))

    def posterior(self, state, subgoal):
        mean, logvar = self.encoder(torch.cat([state, subgoal], -1)).chunk(2, -1)
        return mean, logvar.clamp(-8.0, 30.0)

    def prior_params(self, state):
        """(means (B, K, L), log-variances (B, K, L), log mixture weights (B, K))."""
        out = self.prior_net(state)
        logits = out[:, -self.modes:]
        mean, logvar = out[:, :-self.modes].view(-1, self.modes, 2 * self.latent_dim).chunk(2, -1)
        return mean, logvar.clamp(-8.0, 30.0), F.log_softmax(logits, -1)

    def decode(self, state, z):
        return self.decoder(torch.cat([state, z], -1))

    @torch.no_grad()
    def sample(self, state):
        """A subgoal from the prior: z ~ p(z | s) (a mode, then its Gaussian, for gmm), g = D(s, z)."""
        if self.prior == "gaussian":
            z = torch.randn(len(state), self.latent_dim, device=state.device)
        else:
            mean, logvar, log_w = self.prior_params(state)
            k = torch.distributions.Categorical(logits=log_w).sample()
            rows = torch.arange(len(state), device=state.device)
            z = mean[rows, k] + (0.5 * logvar[rows, k]).exp() * torch.randn_like(mean[rows, k])
        return self.decode(state, z)


def gaussian_log_prob(z, mean, logvar):
    """log N(z; mean, diag(exp(logvar))), summed over the last dimension."""
    return -0.5 * (((z - mean) ** 2) / logvar.exp() + logvar + math.log(2 * math.pi)).sum(-1)


def planner_loss(planner: SubgoalPlanner, state, subgoal, kl_weight: float):
    """-ELBO = ||(D(s, z) - g) / sigma||^2 (mean over dims; sigma = planner.subgoal_scale, the data's std per
    dimension, or 1: robomimic) + kl_weight * KL(q(z | s, g) || p(z | s)). N(0, I) prior: the closed form
    KL = sum_d KL_d, KL_d = -1/2 (1 + logvar_d - mean_d^2 - exp(logvar_d)); gmm prior: the one-sample estimate
    log q(z | s, g) - log sum_k w_k N(z; m_k, v_k) at the reparameterised z. Returns (loss, reconstruction, KL,
    KL per latent dimension (gaussian prior; None for gmm))."""
    mean, logvar = planner.posterior(state, subgoal)
    z = mean + (0.5 * logvar).exp() * torch.randn_like(mean)
    reconstruction = (((planner.decode(state, z) - subgoal) / planner.subgoal_scale) ** 2).mean()
    kl_per_dim = None
    if planner.prior == "gaussian":
        kl_per_dim = (-0.5 * (1 + logvar - mean ** 2 - logvar.exp())).mean(0)
        kl = kl_per_dim.sum()
    else:
        p_mean, p_logvar, log_w = planner.prior_params(state)
        log_p = torch.logsumexp(log_w + gaussian_log_prob(z.unsqueeze(1), p_mean, p_logvar), -1)
        kl = (gaussian_log_prob(z, mean, logvar) - log_p).mean()
    return reconstruction + kl_weight * kl, reconstruction, kl, kl_per_dim


def action_mse(policy: TanhPolicy, actions, *inputs, mask=None):
    """L = E ||pi(inputs) - a||^2 (mean over action dimensions and the batch rows where mask is 1)."""
    err = ((policy(*inputs) - actions) ** 2).mean(-1)
    return err.mean() if mask is None else (err * mask).sum() / mask.sum().clamp(min=1.0)


def episode_last_rows(ends: np.ndarray) -> np.ndarray:
    """For every row, the last row of its episode (`ends` marks each episode's last row; a trailing
    unmarked stretch counts as one episode ending at the data's last row)."""
    n = len(ends)
    last = np.flatnonzero(ends)
    if not len(last) or last[-1] != n - 1:
        last = np.r_[last, n - 1]
    return last[np.searchsorted(last, np.arange(n))]


def window_action_mse(policy: RecurrentSubgoalPolicy, states, actions, subgoal, inside):
    """The recurrent policy's L = E ||pi(s_{t..t+H-1}, g) - a||^2 over the window's rows inside the episode."""
    err = ((policy(states, subgoal)[0] - actions) ** 2).mean(-1)
    return (err * inside).sum() / inside.sum()


def subgoal_indices(rows, offsets, episode_last):
    """The row whose next state is s_{t+k} for each row t and offset k >= 1: min(t + k - 1, episode's last
    row), so a subgoal past the episode's end is its final state (numpy arrays or tensors)."""
    lib = torch if torch.is_tensor(rows) else np
    return lib.minimum(rows + offsets - 1, episode_last[rows])


class GoalData:
    """Rows (state, goal, action) and every row's next state as tensors on the device, sampled at random on
    the device with two subgoals: s_{t+H} for the planner, and for the low-level policy the state at the end
    of the H-step window the row falls in, s_{t+k} with k uniform in 1..H (`window`, what a rollout that
    redraws its subgoal every H steps presents; HBC's RNN sees the same) or s_{t+H} (`fixed`)."""

    def __init__(self, observations, actions, next_observations, ends, terminals, device, horizon: int = 1,
                 policy_subgoal: str = "window"):
        if policy_subgoal not in ("window", "fixed"):
            raise SystemExit(f"error: unknown --policy-subgoal '{policy_subgoal}'; choose window or fixed.")
        def to_tensor(x):
            return torch.as_tensor(np.asarray(x, np.float32), device=device)

        self.state, self.goal = to_tensor(observations[:, :STATE]), to_tensor(observations[:, STATE:STATE + 2])
        self.actions, self.next_state = to_tensor(actions), to_tensor(next_observations[:, :STATE])
        self.episode_last = torch.as_tensor(episode_last_rows(ends), device=device)
        self.reached = to_tensor(np.asarray(terminals, bool)[episode_last_rows(ends)])  # its episode ended at the goal
        self.horizon, self.window = horizon, policy_subgoal == "window"
        self.size, self.device = len(self.actions), device

    def sample(self, batch_size: int):
        """(state, goal, action, planner subgoal s_{t+H}, low-level policy subgoal, 1 where the row's episode
        reached its goal)."""
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        planner_goal = self.next_state[subgoal_indices(idx, self.horizon, self.episode_last)]
        offset = torch.randint(1, self.horizon + 1, (batch_size,), device=self.device) if self.window else self.horizon
        policy_goal = self.next_state[subgoal_indices(idx, offset, self.episode_last)]
        return self.state[idx], self.goal[idx], self.actions[idx], planner_goal, policy_goal, self.reached[idx]

    def sample_windows(self, batch_size: int):
        """H-step windows of one episode for the recurrent policy: states (B, H, S), actions (B, H, A), the
        window's subgoal s_{t+H} (B, S), and 1 on the rows inside the episode (B, H)."""
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        rows = idx[:, None] + torch.arange(self.horizon, device=self.device)
        last = self.episode_last[idx][:, None]
        inside = (rows <= last).float()
        rows = torch.minimum(rows, last)
        subgoal = self.next_state[subgoal_indices(idx, self.horizon, self.episode_last)]
        return self.state[rows], self.actions[rows], subgoal, inside


@torch.no_grad()
def rollout(env_name: str, task: str, policy, episodes: int, seed: int, device, subgoal_horizon: int = 0,
            planner: SubgoalPlanner | None = None) -> dict:
    """`episodes` episodes of `task` side by side, one batched forward per env step. With a planner, the
    policy is the low-level pi(s, g) and g is redrawn from the planner every `subgoal_horizon` steps;
    without, the policy is goal-conditioned pi(s, goal). Episodes end at success or the time limit.
    Returns each episode's success, length and path (x, y) and all its (obs, action) rows."""
    start, goal = TASKS[env_name][task]
    envs = [make_env(env_name) for _ in range(episodes)]
    limit = envs[0].spec.max_episode_steps
    options = {"reset_cell": np.array(start), "goal_cell": np.array(goal)}
    obs = np.stack([env.reset(seed=seed + i, options=options)[0] for i, env in enumerate(envs)])
    alive, success = np.ones(episodes, bool), np.zeros(episodes, bool)
    lengths, paths, rows = np.zeros(episodes, int), [[o[:2].copy()] for o in obs], [[] for _ in range(episodes)]
    subgoal = None
    for t in range(limit):
        running = np.flatnonzero(alive)
        if not len(running):
            break
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device)
        if planner is not None:
            if t % subgoal_horizon == 0:
                subgoal, memory = planner.sample(obs_t[:, :STATE]), None
            if getattr(policy, "recurrent", False):
                actions, memory = policy(obs_t[:, None, :STATE], subgoal, memory)
                actions = actions[:, 0].float().cpu().numpy()
            else:
                actions = policy(obs_t[:, :STATE], subgoal).float().cpu().numpy()
        else:
            actions = policy(obs_t[:, :STATE], obs_t[:, STATE:STATE + 2]).float().cpu().numpy()
        for i in running:
            rows[i].append((obs[i].copy(), actions[i]))
            obs[i], _, _, _, info = envs[i].step(actions[i])
            lengths[i] += 1
            paths[i].append(obs[i][:2].copy())
            success[i] = info["success"]
            alive[i] = not success[i] and t + 1 < limit
    for env in envs:
        env.close()
    return {"success": success, "lengths": lengths, "paths": [np.array(p) for p in paths], "rows": rows}


def task_score(env_name: str, task: str, success_rate: float) -> float:
    lo, hi = TASK_REFS[env_name][task]
    return 100.0 * (success_rate - lo) / (hi - lo)


def successful_rows(result: dict) -> tuple[np.ndarray, np.ndarray]:
    """Stage 2's filter: the (obs, action) rows of the rollouts that succeeded, and only those."""
    rows = [r for ok, episode in zip(result["success"], result["rows"]) if ok for r in episode]
    if not rows:
        return np.zeros((0, STATE + 2), np.float32), np.zeros((0, 2), np.float32)
    return np.stack([o for o, _ in rows]).astype(np.float32), np.stack([a for _, a in rows]).astype(np.float32)


def step_each(optimizers: dict, losses: dict, pairs) -> None:
    """Separate networks: each (network name, loss key) pair steps only that network's optimiser on its loss."""
    for name, key in pairs:
        optimizers[f"{name}_optimizer"].zero_grad(set_to_none=True)
        losses[key].backward()
        optimizers[f"{name}_optimizer"].step()


class GTITraining:
    """The two stages as one update(step) for the shared loop: stage 1 (planner and low-level policy, with the gcbc
    baseline on the same batches) for the first total_steps - stage2_steps steps, then stage 2, which first collects
    its rollouts (`stage2_collected`; `stage2_rollouts` holds the successful ones, None if none succeeded)."""

    def __init__(self, nets: dict, optimizers: dict, demos: GoalData, run: Run, args: Args, device):
        self.nets, self.optimizers, self.demos = nets, optimizers, demos
        self.run, self.args, self.device = run, args, device
        self.stage1_steps = args.total_steps - args.stage2_steps
        self.stage2_collected, self.stage2_rollouts = False, None

    def update(self, step: int) -> dict:
        if step < self.stage1_steps:
            return self.stage1_update()
        if not self.stage2_collected:
            self.collect_stage2_rollouts()
        return self.stage2_update()

    def stage1_update(self) -> dict:
        """The planner's ELBO, the low-level policy's subgoal BC and gcbc's goal BC, on one batch of demonstrations."""
        args, demos, low_level = self.args, self.demos, self.nets["low_level"]
        state, goal, actions, planner_goal, policy_goal, reached = demos.sample(args.batch_size)
        loss, reconstruction, kl, kl_per_dim = planner_loss(self.nets["planner"], state, planner_goal, args.kl_weight)
        losses = {"planner_loss": loss, "reconstruction": reconstruction, "kl": kl,
                  "low_level_loss": action_mse(low_level, actions, state, policy_goal) if args.low_level == "mlp"
                  else window_action_mse(low_level, *demos.sample_windows(args.batch_size)),
                  "gcbc_loss": action_mse(self.nets["gcbc"], actions, state, goal, mask=reached)}
        step_each(self.optimizers, losses, [("planner", "planner_loss"), ("low_level", "low_level_loss"),
                                            ("gcbc", "gcbc_loss")])
        if kl_per_dim is not None:  # which latents carry information (a used one has KL well above 0)
            losses |= {f"kl_dim{i}": v for i, v in enumerate(kl_per_dim.detach())}
        return losses

    def collect_stage2_rollouts(self) -> None:
        """Stage 2's data: stage-1 rollouts from S_A toward G_B, the successes kept (deterministic for given
        weights and seed, so a resumed run collects the same ones again); logged at the last stage-1 step."""
        args, seed = self.args, 20_000 + 1000 * self.args.seed
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            result = rollout(args.env, "held_out", self.nets["low_level"], args.stage2_rollouts, seed, self.device,
                             args.subgoal_horizon, self.nets["planner"])
        obs, actions = successful_rows(result)
        if len(obs):
            self.stage2_rollouts = GoalData(obs, actions, obs, np.zeros(len(obs), bool), np.ones(len(obs), bool),
                                            self.device)
        self.stage2_collected = True
        self.run.log(self.stage1_steps, {"stage2/rollout_success": float(result["success"].mean()),
                                         "stage2/kept_rows": len(obs)})
        if not len(obs):
            print("warning: no stage-1 rollout reached G_B; stage 2 trains on the demonstrations alone",
                  file=sys.stderr)

    def stage2_update(self) -> dict:
        """Goal BC of the stage-2 policy on demonstrations and, --stage2-rollout-fraction of each batch, rollouts."""
        args = self.args
        n_rollout_rows = 0 if self.stage2_rollouts is None else round(args.batch_size * args.stage2_rollout_fraction)
        state, goal, actions, _, _, reached = self.demos.sample(args.batch_size - n_rollout_rows)
        if n_rollout_rows:
            more_state, more_goal, more_actions, _, _, more_reached = self.stage2_rollouts.sample(n_rollout_rows)
            state, goal = torch.cat([state, more_state]), torch.cat([goal, more_goal])
            actions, reached = torch.cat([actions, more_actions]), torch.cat([reached, more_reached])
        losses = {"stage2_loss": action_mse(self.nets["stage2"], actions, state, goal, mask=reached)}
        step_each(self.optimizers, losses, [("stage2", "stage2_loss")])
        return losses

    def evaluate(self) -> dict:
        """Every policy on every task; the headline is the current GTI policy's (stage 1 until stage 2 has started,
        then stage 2) normalised score on the held-out task."""
        return evaluate_tasks(self.nets, self.args, self.device, self.stage2_collected, self.run.dir / "rollouts.png")


def evaluate_tasks(nets: dict, args: Args, device, stage2_started: bool, plot_path) -> dict:
    """Every policy (gcbc, stage 1 and, once started, stage 2) on every task, each from the same seeds; with --plot
    and stage 2 started, their paths drawn to `plot_path`."""
    policies = {"gcbc": (nets["gcbc"], None), "stage1": (nets["low_level"], nets["planner"])}
    if stage2_started:
        policies["stage2"] = (nets["stage2"], None)
    metrics, results = {}, {}
    seed = 10_000 + 1000 * args.seed
    for policy_name, (policy, planner) in policies.items():
        for task in TASKS[args.env]:
            with torch.random.fork_rng():
                torch.manual_seed(seed)
                result = rollout(args.env, task, policy, args.eval_episodes, seed, device, args.subgoal_horizon,
                                 planner)
            rate = float(result["success"].mean())
            metrics[f"eval/{policy_name}/{task}/success"] = rate
            metrics[f"eval/{policy_name}/{task}/normalized_score"] = task_score(args.env, task, rate)
            # failures count with the time limit
            metrics[f"eval/{policy_name}/{task}/episode_length"] = float(result["lengths"].mean())
            results[(policy_name, task)] = result
    headline = "stage2" if stage2_started else "stage1"
    rate = metrics[f"eval/{headline}/held_out/success"]
    metrics |= {"eval/return_mean": rate, "eval/return_std": math.sqrt(rate * (1 - rate)),
                "eval/normalized_score": metrics[f"eval/{headline}/held_out/normalized_score"]}
    if args.plot and stage2_started:
        plot_rollouts(args.env, results, plot_path)
    return metrics


def check_args(args: Args) -> None:
    if args.env not in TASKS:
        raise SystemExit(f"error: gti.py needs a maze with crossing tasks ({', '.join(TASKS)}), not '{args.env}'.")
    if not 0 < args.stage2_steps < args.total_steps:
        raise SystemExit(f"error: --stage2-steps must be between 0 and --total-steps ({args.total_steps}), "
                         f"got {args.stage2_steps}.")
    if args.subgoal_scale not in ("std", "none"):
        raise SystemExit(f"error: unknown --subgoal-scale '{args.subgoal_scale}'; choose std or none.")
    if not 0.0 < args.stage2_rollout_fraction <= 1.0:
        raise SystemExit("error: --stage2-rollout-fraction must be in (0, 1].")


def main(args: Args) -> dict:
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    set_seed(args.seed)
    device = pick_device(args.device)
    check_args(args)
    data = load_data(args)
    if "held_out_task" not in data["attrs"]:
        raise SystemExit("error: gti.py trains on crossing data (two demonstrated tasks, the held-out pair absent); "
                         "this file is not one: use --dataset crossing (python -m datasets.build --env "
                         f"{args.env} --dataset crossing).")
    demos = GoalData(data["observations"], data["actions"], data["next_observations"],
                     data["terminals"] | data["timeouts"], data["terminals"], device, args.subgoal_horizon,
                     args.policy_subgoal)
    act_dim = data["actions"].shape[1]
    planner = SubgoalPlanner(STATE, args.latent_dim, args.planner_hidden, args.prior, args.prior_modes).to(device)
    if args.subgoal_scale == "std":
        std = demos.next_state.std(0)
        planner.subgoal_scale.copy_(torch.where(std > 1e-6, std, 1.0))  # a constant dimension keeps weight 1
    if args.low_level not in ("mlp", "lstm"):
        raise SystemExit(f"error: unknown --low-level '{args.low_level}'; choose mlp or lstm.")
    low_level = (TanhPolicy if args.low_level == "mlp" else RecurrentSubgoalPolicy)(
        2 * STATE, act_dim, args.policy_hidden).to(device)  # pi(a | s, subgoal)
    gcbc = TanhPolicy(STATE + 2, act_dim, args.policy_hidden).to(device)  # pi(a | s, goal), demonstrations only
    stage2 = TanhPolicy(STATE + 2, act_dim, args.policy_hidden).to(device)  # pi(a | s, goal), stage 2
    nets = {"planner": planner, "low_level": low_level, "gcbc": gcbc, "stage2": stage2}
    optimizers = {f"{k}_optimizer": torch.optim.Adam(m.parameters(), lr=args.lr, fused=True) for k, m in nets.items()}
    run = Run("gti", args)
    run.write_config(device, data)
    training = GTITraining(nets, optimizers, demos, run, args, device)
    return train(args, run, device, nets | optimizers, training.update, None, None, evaluator=training.evaluate)


def plot_rollouts(env_name: str, results: dict, out) -> None:
    """One panel per policy and task: the maze's walls, the paths (green: reached the goal), start and goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = make_env(env_name)
    maze = env.unwrapped.maze
    walls = np.array(maze.maze_map) == 1
    env.close()
    policy_names = sorted({p for p, _ in results}, key=["gcbc", "stage1", "stage2"].index)
    tasks = list(TASKS[env_name])
    fig, axes = plt.subplots(len(policy_names), len(tasks), figsize=(3.2 * len(tasks), 3.2 * len(policy_names)),
                             squeeze=False)
    half_w, half_h = walls.shape[1] * maze.maze_size_scaling / 2, walls.shape[0] * maze.maze_size_scaling / 2
    for row, policy_name in enumerate(policy_names):
        for col, task in enumerate(tasks):
            ax, result = axes[row][col], results[(policy_name, task)]
            ax.imshow(walls, cmap="Greys", vmin=0, vmax=1.5, extent=(-half_w, half_w, -half_h, half_h))
            for ok, path in zip(result["success"], result["paths"]):
                ax.plot(path[:, 0], path[:, 1], color="tab:green" if ok else "tab:red", lw=0.6, alpha=0.5)
            start_cell, goal_cell = TASKS[env_name][task]
            for (r, c), marker in ((start_cell, "o"), (goal_cell, "*")):
                ax.plot((c + 0.5) * maze.maze_size_scaling - half_w, half_h - (r + 0.5) * maze.maze_size_scaling,
                        marker, color="tab:blue", ms=10)
            ax.set_title(f"{policy_name} · {task}: {result['success'].mean():.0%}", fontsize=9)
            ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(out)


# ---- shared helpers: identical in every script (tests check) ----
# The plumbing every script needs besides its method, which a reader may skip: the env table, loading and
# checking the data, the option checks, the run directory and the training loop with its evaluation. Copied on
# purpose so that each script runs on its own: edit bc.py's copy, then run `python tools/sync_helpers.py`.
import json, math, os, random, re, subprocess, sys, time  # noqa: E401,E402
from pathlib import Path  # noqa: E402
import numpy as np  # noqa: E402

# The env table, the one source (datasets/envs.py is checked against it): name -> (gymnasium id, D4RL reference
# return of a random policy, of an expert).
ENVS = {"hopper": ("Hopper-v5", -20.272305, 3234.3), "halfcheetah": ("HalfCheetah-v5", -280.178953, 12135.0),
        "walker2d": ("Walker2d-v5", 1.629008, 4592.3), "ant": ("Ant-v5", -325.6, 3879.7),
        # PointMaze: references measured as Minari does (100 episodes of a uniform random policy / the waypoint
        # controller of datasets/maze.py); observations flattened to (x, y, vx, vy, goal_x, goal_y)
        "pointmaze-umaze": ("PointMaze_UMaze-v3", 15.03, 230.37),
        "pointmaze-medium": ("PointMaze_Medium-v3", 14.77, 465.51),
        "pointmaze-large": ("PointMaze_Large-v3", 5.84, 593.36)}
KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert", "pure", "eps-1", "eps-3", "gauss-1", "gauss-3",
         "pure-unclipped", "eps-1-unclipped", "eps-3-unclipped", "gauss-1-unclipped", "gauss-3-unclipped", "maze2d",
         "crossing")
REPO = Path(__file__).resolve().parents[1]
COUNTS_THAT_MAY_BE_ZERO = ("seed", "threads", "eval_every", "eval_episodes")  # their help says what 0 means


class DataError(SystemExit):
    """A problem with the input data: stops the run with one message naming the problem and the fix."""
    def __init__(self, msg):
        super().__init__(f"error: {msg}")


def set_seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(name: str) -> torch.device:
    """--device: auto (CUDA when present), cpu, cuda or cuda:N."""
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but no CUDA device is visible; use --device cpu or auto.")
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name)


def check_options(args) -> None:
    """One clear error, before any work, for an option value the script cannot use: an unknown --device or
    --precision, or an integer size or count below 1 (below 0 for the options whose help gives 0 a meaning: the
    common ones above and those a script's Args lists in `may_be_zero`)."""
    if args.device not in ("auto", "cpu", "cuda") and not re.fullmatch(r"cuda:\d+", args.device):
        raise SystemExit(f"error: --device {args.device!r} is not a device here; choose auto, cpu, cuda or cuda:N.")
    if getattr(args, "precision", "fp32") not in ("fp32", "bf16", "auto"):
        raise SystemExit(f"error: --precision {args.precision!r} is not offered; choose fp32, bf16 or auto.")
    for name, field in args.__dataclass_fields__.items():
        value = getattr(args, name)
        if not re.search(r"\bint\b", str(field.type)) or value is None or isinstance(value, bool):
            continue
        least = 0 if name in COUNTS_THAT_MAY_BE_ZERO + getattr(args, "may_be_zero", ()) else 1
        if any(v < least for v in (value if isinstance(value, tuple) else (value,))):
            raise SystemExit(f"error: --{name.replace('_', '-')} {value}: must be a whole number >= {least}.")


def make_env(name: str):
    """The gymnasium env of a table name: the one place that makes envs (PointMaze: registered, obs flattened)."""
    import gymnasium as gym

    if not name.startswith("pointmaze-"):
        return gym.make(ENVS[name][0])
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float32)
    return gym.wrappers.TransformObservation(gym.make(ENVS[name][0]), lambda o: np.concatenate(
        [o["observation"], o["desired_goal"]]).astype(np.float32), space)


def normalized_score(env: str, ret):
    """100 * (return - random) / (expert - random), with D4RL's reference returns (PointMaze: measured here)."""
    _, lo, hi = ENVS[env]
    return 100.0 * (np.asarray(ret) - lo) / (hi - lo)


def load_hdf5(path) -> dict:
    """A D4RL-layout HDF5 file (ours or an original D4RL file) as float32/bool arrays. Without `next_observations`
    (original D4RL files), D4RL's `qlearning_dataset` convention: s' = observations[i+1], the last step of each
    timeout-closed episode dropped and its flag moved to the step before (attrs get `timeout_step_dropped`)."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise DataError(f"dataset file {path} does not exist.")
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in f]
            if missing:
                raise DataError(f"{path} lacks the D4RL keys {missing}; is it a D4RL-layout file?")
            d = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals", "timeouts",
                                       "next_observations") if k in f}
            attrs = dict(f.attrs)
    except OSError as e:
        raise DataError(f"{path} is not a readable HDF5 file ({e}); it may be truncated or corrupt: "
                        f"delete it and build it again (python -m datasets.build ...).") from None
    n = len(d["rewards"])
    if any(len(v) != n for v in d.values()):
        raise DataError(f"{path}: arrays have different lengths { {k: len(v) for k, v in d.items()} }.")
    d["timeouts"] = d.get("timeouts", np.zeros(n, bool)).astype(bool)
    d["terminals"] = d["terminals"].astype(bool)
    if "next_observations" not in d:
        keep = np.flatnonzero(~d["timeouts"][:-1])  # drop timeout steps: their s' is another episode's start
        d["next_observations"] = d["observations"][keep + 1]
        ends_episode = d["timeouts"][keep + 1] & ~d["terminals"][keep]  # the next row was the dropped timeout step
        d = {k: (v[keep] if k != "next_observations" else v) for k, v in d.items()}
        d["timeouts"] = ends_episode
        attrs["timeout_step_dropped"] = True
    out = {k: d[k].astype(np.float32) for k in ("observations", "actions", "rewards", "next_observations")}
    return out | {"terminals": d["terminals"], "timeouts": d["timeouts"], "attrs": attrs}


def load_minari(dataset_id: str) -> dict:
    """A locally stored Minari dataset (MINARI_DATASETS_PATH) as the same arrays as load_hdf5."""
    try:
        import minari
        ds = minari.load_dataset(dataset_id, download=False)
    except Exception as e:  # noqa: BLE001  minari raises several types for a missing dataset
        raise DataError(f"cannot load Minari dataset '{dataset_id}' locally ({e}); check the id and "
                        f"MINARI_DATASETS_PATH (downloads are not possible here).") from None
    episodes = list(ds.iterate_episodes())
    joined = lambda part, dtype=np.float32: np.concatenate([part(ep) for ep in episodes]).astype(dtype)
    out = {"observations": joined(lambda ep: ep.observations[:-1]), "actions": joined(lambda ep: ep.actions),
           "rewards": joined(lambda ep: ep.rewards), "next_observations": joined(lambda ep: ep.observations[1:]),
           "terminals": joined(lambda ep: ep.terminations, bool),
           "timeouts": joined(lambda ep: ep.truncations & ~ep.terminations, bool)}
    env_id = ds.spec.env_spec.id if ds.spec.env_spec is not None else ""
    return out | {"attrs": {"minari_id": dataset_id, "minari_dataset_version": str(ds.spec.version), "env_id": env_id,
                            "env_spec": str(ds.spec.env_spec)}}


def dataset_path(args) -> Path:
    """The built dataset's file, (re)built first (a subprocess, with its progress) if it is missing or
    stale: made by an older recipe or from policies the manifest no longer ships (`datasets.build --check`)."""
    data_dir = Path(os.environ.get("OFFRL_DATA_DIR", REPO / "datasets" / "data"))
    path = data_dir / f"offrl-{args.env}-{args.dataset}-s0.hdf5"
    has_builder = (REPO / "datasets" / "build.py").exists()
    build = [sys.executable, "-m", "datasets.build", "--env", args.env, "--dataset", args.dataset]
    if path.exists():
        if not has_builder:
            return path
        check = subprocess.run(build + ["--check", str(path)], cwd=REPO, capture_output=True, text=True)
        if check.returncode == 0:
            return path
        if check.returncode != 3:
            raise DataError(f"checking {path} failed: {check.stderr.strip() or check.stdout.strip()}")
        print(f"{path.name} is {check.stdout.strip()}; building it again ...", file=sys.stderr, flush=True)
    elif not has_builder:
        raise DataError(f"{path} is missing and the dataset builder (datasets/) is not beside this script; "
                        f"pass --dataset-path FILE.")
    else:
        print(f"building {path.name} (first use) ...", file=sys.stderr, flush=True)
    if subprocess.run(build + ["--out", str(path)], cwd=REPO).returncode != 0:
        raise DataError(f"building the dataset failed: {' '.join(build + ['--out', str(path)])}")
    return path


def load_data(args, keep_unclipped_actions: bool = False) -> dict:
    """Load and check the data named by --env/--dataset, --dataset-path or --minari-id. Without --env: hopper,
    or a Minari dataset's own env (its recorded env spec); an --env that contradicts the spec is an error. A file
    whose actions are recorded unclipped (attribute `actions_recorded`, mjrl's convention) gets them clipped to
    the action space, the actions the env applied, unless `keep_unclipped_actions`."""
    if args.env is not None and args.env not in ENVS:
        raise DataError(f"unknown env '{args.env}'; choose one of {', '.join(ENVS)}.")
    if args.minari_id:
        data = load_minari(args.minari_id)
        env_id = data["attrs"]["env_id"]
        recorded = next((n for n, v in ENVS.items() if v[0].split("-v")[0] == env_id.split("-v")[0]), None)
        if args.env is None and recorded is None:
            raise DataError(f"Minari dataset '{args.minari_id}' records the env '{env_id}', which is not in the env "
                            f"table ({', '.join(ENVS)}); pass --env.")
        if args.env is not None and recorded is not None and recorded != args.env:
            raise DataError(f"--env {args.env}, but Minari dataset '{args.minari_id}' was collected in {env_id}; "
                            f"drop --env or pass --env {recorded}.")
        args.env = args.env or recorded
    else:
        args.env = args.env or "hopper"
        if args.dataset_path is None and args.dataset not in KINDS:
            raise DataError(f"unknown dataset '{args.dataset}'; choose one of {', '.join(KINDS)}.")
        path = Path(args.dataset_path or dataset_path(args))
        data = load_hdf5(path)
        data["attrs"] |= {"file": str(path), "file_sha256": file_sha256(path)}  # config.json records which bytes
    env = make_env(args.env)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    env.close()
    got = (data["observations"].shape[1:], data["actions"].shape[1:])
    if got != ((obs_dim,), (act_dim,)):
        raise DataError(f"the data has observations {got[0]} and actions {got[1]}, but {ENVS[args.env][0]} has "
                        f"({obs_dim},) and ({act_dim},); pass the --env the data was collected in.")
    for k in ("observations", "actions", "rewards", "next_observations"):
        if not np.isfinite(data[k]).all():
            raise DataError(f"the data's '{k}' contain NaN or inf ({(~np.isfinite(data[k])).sum()} values); "
                            f"rebuild or clean the file.")
    if str(data["attrs"].get("actions_recorded", "as applied")) == "unclipped" and not keep_unclipped_actions:
        data["actions"] = np.clip(data["actions"], low, high)
        data["attrs"]["actions_clipped_on_load"] = True
    return data


def dataset_kind(args, data: dict) -> str | None:
    """The data's kind (medium, medium-replay, ...), for a script's per-task settings: --dataset for a built
    dataset; else the file's own `dataset` attribute, or the kind that a D4RL file name or a Minari id carries
    (hopper-medium-replay-v2.hdf5, mujoco/hopper/medium-v0); None where neither says. An `*-unclipped` kind
    counts as its noisy kind (pure-unclipped: pure)."""
    if not (args.dataset_path or args.minari_id):
        return args.dataset.removesuffix("-unclipped")
    kind = data["attrs"].get("dataset")
    if kind is not None:
        return (kind.decode() if isinstance(kind, bytes) else str(kind)).removesuffix("-unclipped")
    name = Path(args.dataset_path).stem if args.dataset_path else args.minari_id
    found = re.search(r"(?:^|[-/])(random|medium-replay|medium-expert|medium|expert)-v\d+$", name)
    return found.group(1) if found else None


@torch.no_grad()
def evaluate(env_name: str, act, episodes: int, seed: int, obs_mean, obs_std, device) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths (env steps) of `episodes` episodes run side by side; `act` maps a batch of normalised
    states to actions. A return can fall because the agent falls earlier: the length tells which."""
    envs = [make_env(env_name) for _ in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    returns, lengths, alive = np.zeros(episodes), np.zeros(episodes, int), np.ones(episodes, bool)
    while alive.any():
        live = np.flatnonzero(alive)
        s = (torch.as_tensor(obs[live], dtype=torch.float32, device=device) - obs_mean) / obs_std
        actions = act(s).float().cpu().numpy()
        for j, i in enumerate(live):
            obs[i], r, term, trunc, _ = envs[i].step(actions[j])
            returns[i] += r
            lengths[i] += 1
            alive[i] = not (term or trunc)
    for e in envs:
        e.close()
    return returns, lengths


def data_source(attrs: dict) -> dict:
    """Which data a run trained on, for config.json and summary.json (runs of different sources never share a
    table cell): this project's built file (its recipe), another HDF5 file such as D4RL's, or a Minari dataset."""
    if "minari_id" in attrs:
        return {"source": "minari", "id": attrs["minari_id"], "version": attrs.get("minari_dataset_version", "")}
    source = {"source": "built" if "recipe_version" in attrs else "file", "name": Path(attrs["file"]).name,
              "sha256": attrs["file_sha256"]}
    return source | ({"recipe": f"{attrs['env']}-{attrs['dataset']} v{attrs['recipe_version']}"}
                     if source["source"] == "built" else {})


def file_sha256(path: Path) -> str:
    import hashlib

    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def platform_record() -> dict:
    """What the numbers depend on besides the code and the seed: package versions, the CPU and its vector
    features, numpy's BLAS. BLAS picks its float32 kernels by CPU, so a dataset build or a run gives the same
    bytes again only where this record is the same. Built files carry it as `built_with_*` attributes."""
    import importlib.metadata
    import platform

    version = lambda name: next((d.version for d in importlib.metadata.distributions(name=name)), "not installed")
    record = {"python": platform.python_version()}
    record |= {name: version(name) for name in ("numpy", "torch", "gymnasium", "mujoco", "h5py")}
    cpu = {"model name": platform.processor() or platform.machine(), "flags": ""}
    if Path("/proc/cpuinfo").exists():  # Linux: the first CPU's entry
        first = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
        cpu |= dict(map(str.strip, line.split(":", 1)) for line in first.splitlines() if ":" in line)
    features = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16") if f in cpu["flags"].split()]
    record["cpu"] = cpu["model name"] + (f" ({' '.join(features) or 'no avx2'})" if cpu["flags"] else "")
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        record["blas"] = f"{blas.get('name')} {blas.get('version')}"
    except (TypeError, KeyError, AttributeError):
        record["blas"] = "unknown"
    overrides = ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES")  # kernels forced by hand
    record["kernel_overrides"] = " ".join(f"{k}={os.environ[k]}" for k in overrides if k in os.environ) or "none"
    return record


def atomic_write(path: Path, write) -> None:
    """Nothing half-written after a crash: `write(tmp_path)` fills a temporary file that then replaces `path`."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    tmp.replace(path)


class Run:
    """The run directory: config.json, metrics.jsonl, summary.json, checkpoint.pt (the README's "What a run writes")."""

    def __init__(self, algo: str, args):
        self.algo, self.args = algo, args
        task = args.env + "-" + (Path(args.dataset_path).stem if args.dataset_path else args.minari_id or args.dataset)
        prefix = f"{algo}__{task.replace('/', '_')}__s{args.seed}__"
        root = Path(args.run_dir)
        unfinished = sorted(d for d in root.glob(prefix + "*") if (d / "checkpoint.pt").exists()
                            and not (d / "summary.json").exists()) if args.resume else []
        if args.resume and not unfinished:
            print(f"--resume: no unfinished run {prefix}* under {root}; starting a new one", file=sys.stderr)
        self.dir = unfinished[-1] if unfinished else root / (prefix + time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.t0, self.wall_offset, self.wandb, self.data_source = time.time(), 0.0, None, None
        if args.track:
            import wandb
            self.wandb = wandb.init(project=args.wandb_project, entity=args.wandb_entity, config=vars(args),
                                    name=self.dir.name, dir=str(self.dir))

    def write_config(self, device: torch.device, data: dict) -> None:
        """The options, the code's commit, the machine (`platform`) and the data: the file's attributes (how and
        where it was built) with its path and sha256: runs whose sha256 agree trained on the same bytes. A resumed
        run rewrites it (the commit and machine of its latest start)."""
        git = subprocess.run("git rev-parse HEAD", shell=True, cwd=REPO, capture_output=True, text=True)
        dev = torch.cuda.get_device_name(device) if device.type == "cuda" else (os.uname().machine + " cpu")
        data_record = {k: (v.decode(errors="replace") if isinstance(v, bytes)  # h5py: numpy scalars, arrays, bytes
                           else v.tolist() if hasattr(v, "tolist") else v) for k, v in data["attrs"].items()}
        self.data_source = data_source(data["attrs"])
        cfg = vars(self.args) | {"algo": self.algo, "git_commit": git.stdout.strip(), "torch": torch.__version__,
                                 "device_name": dev, "threads": torch.get_num_threads(), "platform": platform_record(),
                                 "data_file": data_record, "data_source": self.data_source}
        atomic_write(self.dir / "config.json", lambda tmp: tmp.write_text(json.dumps(cfg, indent=1, default=str)))

    def wall(self) -> float:
        return self.wall_offset + time.time() - self.t0

    def log(self, step: int, metrics: dict) -> None:
        rec = {"step": step, "wall_s": round(self.wall(), 3)} | {k: float(v.detach() if torch.is_tensor(v) else v)
                                                                   for k, v in metrics.items()}
        with open(self.dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self.wandb:
            self.wandb.log(rec, step=step)

    def save_checkpoint(self, step: int, modules: dict, train_s: float) -> None:
        """Weights and optimiser states only (loadable with weights_only=True)."""
        state = {k: m.state_dict() for k, m in modules.items()}
        state |= {"step": step, "train_s": train_s, "wall_s": self.wall(), "torch_rng": torch.get_rng_state()}
        atomic_write(self.dir / "checkpoint.pt", lambda tmp: torch.save(state, tmp))

    def load_checkpoint(self, modules: dict) -> tuple[int, float]:
        """(step, training seconds so far); (0, 0) for a new run. Metrics logged after the checkpoint are
        dropped: the resumed run logs them again, and so is a last line a kill cut short (a record ends in "}")."""
        path, metrics = self.dir / "checkpoint.pt", self.dir / "metrics.jsonl"
        if not (self.args.resume and path.exists()):
            return 0, 0.0
        state = torch.load(path, weights_only=True, map_location="cpu")
        for k, m in modules.items():
            m.load_state_dict(state[k])
        torch.set_rng_state(state["torch_rng"])
        self.wall_offset = state["wall_s"]
        up_to_checkpoint = [l + "\n" for l in (metrics.read_text().splitlines() if metrics.exists() else [])
                            if l.endswith("}") and json.loads(l)["step"] <= state["step"]]
        atomic_write(metrics, lambda tmp: tmp.write_text("".join(up_to_checkpoint)))
        print(f"resumed {self.dir} at step {state['step']}", file=sys.stderr)
        return state["step"], state["train_s"]

    def finish(self, step: int, scores: list, train_s: float, device: torch.device, keep_checkpoint: bool) -> dict:
        summary = {"algo": self.algo, "env": self.args.env, "dataset": self.args.dataset_path or self.args.minari_id
                   or self.args.dataset, "seed": self.args.seed, "total_steps": step,
                   "final_normalized_score": scores[-1] if scores else None,
                   "best_normalized_score": max(scores) if scores else None,
                   "updates_per_s": step / train_s if train_s > 0 else None, "wall_s": round(self.wall(), 3),
                   "device": str(device), "precision": getattr(self.args, "precision", "fp32"),
                   "data_source": self.data_source}
        if not keep_checkpoint:
            (self.dir / "checkpoint.pt").unlink(missing_ok=True)
        atomic_write(self.dir / "summary.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=1)))
        if self.wandb:
            self.wandb.summary.update(summary)
            self.wandb.finish()
        return summary


def check_finite(step: int, losses: dict) -> None:
    """Stop a diverging run with a clear message (called at log steps only: it syncs the device)."""
    bad = {k: float(v.detach()) for k, v in losses.items() if not math.isfinite(float(v.detach()))}
    if bad:
        raise SystemExit(f"error: training diverged at step {step}: {bad}. Lower the learning rate or check the data.")


def log_losses(run: Run, bar, step: int, total_steps: int, losses: dict, seconds: float, last_line: tuple) -> tuple:
    """A log step: stop on a non-finite loss, write the train/ metrics, show the first three on the progress bar.
    Without a terminal (a log file) a plain line with the updates/s since `last_line` (step, training seconds)
    stands in for the bar. Returns the new (step, seconds) of the last plain line."""
    check_finite(step, losses)
    run.log(step, {f"train/{k}": v for k, v in losses.items()})
    shown = {k: f"{float(v.detach()):.4g}" for k, v in list(losses.items())[:3]}
    bar.set_postfix(shown)
    if not bar.disable:
        return last_line
    rate = (step - last_line[0]) / max(seconds - last_line[1], 1e-9)
    speed = f"{rate:.1f} upd/s" if rate >= 1 else f"{1 / max(rate, 1e-9):.1f} s/upd"
    print(f"step {step}/{total_steps}: {speed}, " + ", ".join(f"{k} {v}" for k, v in shown.items()), flush=True)
    return step, seconds


def evaluate_and_log(args, run: Run, bar, step: int, act, normalizer, device, evaluator) -> float:
    """One evaluation, logged; its score. `evaluator()` (a script's own) returns the metrics; without one, `act`
    runs on states normalised by `normalizer.obs_mean` and `.obs_std`."""
    if evaluator is None:
        rets, lengths = evaluate(args.env, act, args.eval_episodes, 10_000 + 1000 * args.seed,
                                 normalizer.obs_mean, normalizer.obs_std, device)
        metrics = {"eval/return_mean": rets.mean(), "eval/return_std": rets.std(),
                   "eval/normalized_score": float(normalized_score(args.env, rets.mean())),
                   "eval/length_mean": float(lengths.mean())}
    else:
        metrics = evaluator()
    score = float(metrics["eval/normalized_score"])
    run.log(step, metrics)
    bar.write(f"step {step}: return {metrics['eval/return_mean']:.1f} ± {metrics['eval/return_std']:.1f}, "
              f"normalized {score:.1f}" + (f", {metrics['eval/length_mean']:.0f} steps per episode"
                                           if "eval/length_mean" in metrics else ""))
    return score


def train(args, run: Run, device: torch.device, modules: dict, update, act, normalizer, evaluator=None) -> dict:
    """The loop every script shares: `update(step)` does one gradient step and returns its losses (tensors,
    read only at log steps); evaluation every eval_every (evaluate_and_log), checkpoints every checkpoint_every,
    a progress bar with updates/s, and the summary. Training time excludes evaluation and checkpoints."""
    from tqdm import tqdm

    step, train_s = run.load_checkpoint(modules)
    scores = [json.loads(l)["eval/normalized_score"] for l in open(run.dir / "metrics.jsonl")
              if "eval/normalized_score" in l] if step else []
    bar = tqdm(total=args.total_steps, initial=step, unit="upd", dynamic_ncols=True, mininterval=1.0,
               disable=not sys.stderr.isatty() and os.environ.get("OFFRL_PROGRESS") != "1")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    t_last, last_line = time.perf_counter(), (step, train_s)
    while step < args.total_steps:
        losses = update(step)
        step += 1
        bar.update(1)
        if step % args.log_every == 0 or step == args.total_steps:
            seconds = train_s + time.perf_counter() - t_last
            last_line = log_losses(run, bar, step, args.total_steps, losses, seconds, last_line)
        is_eval = args.eval_episodes > 0 and ((args.eval_every and step % args.eval_every == 0) or step == args.total_steps)
        is_ckpt = step % args.checkpoint_every == 0 and step < args.total_steps
        if is_eval or is_ckpt:
            sync()
            train_s += time.perf_counter() - t_last
            if is_eval:
                scores.append(evaluate_and_log(args, run, bar, step, act, normalizer, device, evaluator))
            if is_ckpt:
                run.save_checkpoint(step, modules, train_s)
            t_last = time.perf_counter()
    sync()
    train_s += time.perf_counter() - t_last
    bar.close()
    if args.save_model:
        run.save_checkpoint(step, modules, train_s)
    summary = run.finish(step, scores, train_s, device, args.save_model)
    print(json.dumps(summary))
    return summary
# ---- end shared helpers ----


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
