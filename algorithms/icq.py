"""Implicit Constraint Q-learning (ICQ), single-agent.

Yang, Ma, Li, Zheng, Zhang, Huang, Zhao 2021 (NeurIPS), "Believe What You See: Implicit Constraint
Approach for Offline Multi-Agent Reinforcement Learning", https://arxiv.org/abs/2106.03400; official code
https://github.com/YiqinYang/ICQ (`ICQ_softmax/`, `ICQ_mu/`). The multi-agent method is algorithms/icq_ma.py.
Results: benchmark/results/icq.md.

Idea: extrapolation error enters Q-learning through the actions the target evaluates. ICQ evaluates only the
dataset's own next action a' (a SARSA-style target) weighted by the behaviour-regularised optimal policy's
importance ratio exp(Q'(s', a') / beta) / Z(s'); the actor is that policy projected onto a parametric one:
behaviour cloning weighted by the same kind of ratio. Two official estimates of Z (--operator):
  softmax (default; the official D4RL scripts' variant): Z over the batch, with a factor N / alpha:
    y = r + gamma (1 - d) clamp(N / alpha * softmax_batch(Q'(s', a') / beta), 0, 1) Q'(s', a')
    L_pi = -mean( N * softmax_batch((r + gamma Q(s', a') - Q(s, a)) / beta) * log pi(a|s) )
  With near-equal Q's the critic weight is ~1/alpha: the bootstrap is halved (the critic looks about two steps
  ahead), and at beta 600 the actor's weights are uniform: the actor is behaviour cloning.
  mu (the paper's per-state operator): Z(s) = mean of exp(Q'/beta) over 100 actions of a behaviour model (BCQ's
  VAE, fitted first for 100k updates, then frozen) and 10 copies of the data action:
    y = r + gamma (1 - d) clamp(exp(Q'(s', a') / beta) / Z(s'), 0, 1) Q'(s', a')
    L_pi = -mean( exp(Q'(s, a) / beta) / Z(s) * log pi(a|s) )
  The weights average 1 per state: with equal Q's the target is SARSA's, and the actor's weights move only
  where Q varies among the state's actions by a fair fraction of beta.
Defaults follow the official code (ICQ_*/ICQ/icq.py, core.py, main.py): one critic 256-256 ReLU with a
Polyak target (0.995, i.e. tau 5e-3); the actor is the code's awac actor: 4 x 256 ReLU, mean tanh(.), a
state-independent log-std -6 + 6 sigmoid(theta), log pi of the Gaussian on the action itself; the
deterministic action is the mean; batch 32, beta 600, alpha 2, gamma 0.99, Adam 3e-4 (the actor with weight
decay 1e-4), 1M updates, no state normalisation; softmax: critic step first, the actor's advantage from the
updated online critic; mu: every Q from the target critic, taken before the critic step.
Where this script departs from the official code:
  - the code's loader drops every transition marked terminal or timeout, so done is always 0. Here
    terminals are kept with done = 1 (`--drop-episode-ends`: the code's behaviour); a timeout row is
    dropped because its next action a' belongs to no transition of the data. Terminal rows are left out of
    the batch softmax's Z and N;
  - the code keeps the last 1M transitions (a ring buffer) and builds a second critic and a value network it
    never trains: every row kept, the unused networks left out (no flag);
  - mu: the VAE's decoder is bounded by the action space (tanh), where the code scales it by the action's
    dimension (`max_action=act_dim`); Z is taken in log space (logsumexp), the same value without overflow;
  - evaluation every `--eval-every` (10k) on 10 seeded episodes of the v5 envs (the code: every 1000).
Data convention: terminals do not bootstrap; timeouts would, but have no a' and are left out.
Actions recorded unclipped (the `*-unclipped` kinds, mjrl's convention) are clipped to the action space on load.

    python algorithms/icq.py --env hopper --dataset medium [--operator mu]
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
    operator: str = "softmax"
    """softmax: Z estimated over the batch (the official ICQ_softmax, its D4RL scripts' variant); mu: Z estimated
    per state from a behaviour model's actions (the official ICQ_mu, the paper's per-state operator)"""
    beta: float = 600.0
    """temperature of the implicit-constraint weights in the critic target and the actor's weights"""
    alpha: float = 2.0
    """softmax: the critic weight is clamp(N / alpha * softmax(Q'/beta), 0, 1) (mu has no alpha)"""
    behaviour_steps: int = 100_000
    """mu: updates of the behaviour model (a VAE, Adam 1e-3) before ICQ's, then it is frozen"""
    behaviour_samples: int = 100
    """mu: the behaviour model's actions per state in Z(s)"""
    data_action_copies: int = 10
    """mu: copies of the data action among Z(s)'s samples"""
    lr: float = 3e-4
    """Adam learning rate of critic and actor"""
    actor_weight_decay: float = 1e-4
    """the actor's Adam weight decay"""
    gamma: float = 0.99
    """discount"""
    tau: float = 5e-3
    """target network soft-update rate (the code's polyak 0.995)"""
    drop_episode_ends: bool = False
    """the official loader: drop terminal rows too, so no transition ever has done = 1"""
    normalize_states: bool = False
    """standardise states with the dataset's mean and std (the official code does not)"""
    # common options: the same name and meaning in every script
    env: str | None = None
    """hopper, halfcheetah, walker2d or ant (gymnasium MuJoCo v5)"""
    dataset: str = "medium"
    """random, medium, medium-replay, medium-expert, expert (or the noisy kinds pure, eps-1, ...)"""
    dataset_path: str | None = None
    """an HDF5 file in D4RL layout (ours or an original D4RL file) instead of the built dataset"""
    minari_id: str | None = None
    """a Minari dataset id, loaded locally from MINARI_DATASETS_PATH"""
    seed: int = 0
    """random seed (torch, numpy, evaluation episodes)"""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda"""
    total_steps: int = 1_000_000
    """gradient steps"""
    batch_size: int = 32
    """minibatch size (the softmax over the batch estimates Z from it)"""
    eval_every: int = 10_000
    """evaluate every this many steps (0: only at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation (0: no evaluation at all)"""
    log_every: int = 1_000
    """write training losses every this many steps"""
    checkpoint_every: int = 50_000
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


def mlp(d_in: int, hidden, d_out: int) -> nn.Sequential:
    """Linear-ReLU layers of the widths in `hidden`, then a linear output; PyTorch's default init."""
    layers, d = [], d_in
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, d_out))


class QNetwork(nn.Module):
    """Q(s, a), 256-256 ReLU: (B, D), (B, A) -> (B,)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden=(256, 256)):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs, actions):
        return self.net(torch.cat([obs, actions], -1)).squeeze(-1)


class StateIndependentGaussianActor(nn.Module):
    """pi(a|s) = N(tanh(mu(s)), sigma^2), 4 x 256 ReLU, log sigma = -6 + 6 sigmoid(theta) per action dimension
    (the official code's awac actor); log pi is the Gaussian's on the action itself."""

    def __init__(self, obs_dim: int, act_dim: int, hidden=(256, 256, 256, 256)):
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim)
        self.log_std_logits = nn.Parameter(torch.zeros(act_dim))

    def log_prob(self, obs, actions):
        mu = torch.tanh(self.net(obs))
        log_std = -6.0 + 6.0 * torch.sigmoid(self.log_std_logits)
        return (-0.5 * ((actions - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    def forward(self, obs):
        """The deterministic action used for evaluation: the mean tanh(mu(s))."""
        return torch.tanh(self.net(obs))


def implicit_constraint_weight(q_next, beta: float, alpha: float, dones=None):
    """w = clamp(N / alpha * softmax over the batch of Q'(s', a') / beta, 0, 1): exp(Q'/beta) / Z with Z
    estimated on the batch, the importance ratio of the constrained optimal policy to the behaviour one.
    Rows that do not bootstrap (dones) are left out of Z and of N (the code's data has none)."""
    if dones is None:
        return (len(q_next) / alpha * F.softmax(q_next / beta, dim=0)).clamp(0.0, 1.0)
    live = dones < 0.5
    softmax = F.softmax((q_next / beta).masked_fill(~live, float("-inf")), dim=0).nan_to_num(0.0)
    return (live.sum() / alpha * softmax).clamp(0.0, 1.0)


def icq_target(q_next, rewards, dones, gamma: float, beta: float, alpha: float):
    """y = r + gamma (1 - d) w Q'(s', a'), a' the dataset's next action (SARSA-style: no max over actions)."""
    return rewards + gamma * (1.0 - dones) * implicit_constraint_weight(q_next, beta, alpha, dones) * q_next


def actor_weights(advantage, beta: float):
    """N * softmax over the batch of A / beta (Theorem 3's exp(A / beta) / Z, Z on the batch)."""
    return len(advantage) * F.softmax(advantage / beta, dim=0)


def per_state_log_normaliser(q_samples, q_data, beta: float, data_copies: int):
    """log Z(s), Z(s) = the mean of exp(Q(s, a) / beta) over K behaviour-model actions at s (q_samples, (B, K)) and
    `data_copies` copies of the data action (q_data, (B,)): ICQ_mu's estimate of E_mu[exp(Q(s, a) / beta)]."""
    logits = torch.cat([q_samples / beta, (q_data / beta + math.log(data_copies)).unsqueeze(-1)], -1)
    return torch.logsumexp(logits, -1) - math.log(q_samples.shape[-1] + data_copies)


def per_state_weight(q, log_normaliser, beta: float):
    """exp(Q(s, a) / beta) / Z(s): the constrained optimal policy's importance ratio at one state (over the
    samples Z(s) was estimated from, it averages exactly 1)."""
    return torch.exp(q / beta - log_normaliser)


def effective_sample_fraction(weights):
    """Kish's effective sample size over N, (sum w)^2 / (N sum w^2): 1 for uniform weights, 1/N when one sample
    holds all the weight."""
    return weights.sum() ** 2 / (len(weights) * (weights ** 2).sum())


class VAE(nn.Module):
    """Conditional VAE G_w(a | s) of the behaviour policy, 750-750: encoder (s, a) -> N(mu, sigma) over z
    (log sigma clamped to [-4, 15]), decoder (s, z) -> a = tanh(D(s, z)); z ~ N(0, I) clipped to [-0.5, 0.5]
    when sampling."""

    def __init__(self, obs_dim: int, act_dim: int, latent: int):
        super().__init__()
        self.encoder = mlp(obs_dim + act_dim, (750, 750), 2 * latent)
        self.decoder = mlp(obs_dim + latent, (750, 750), act_dim)
        self.latent = latent

    def forward(self, obs, actions):
        """Reconstruction tanh(D(s, z)) with z = mu + sigma * eps from the encoder, and mu, log sigma."""
        mean, log_std = self.encoder(torch.cat([obs, actions], -1)).chunk(2, -1)
        log_std = log_std.clamp(-4, 15)
        z = mean + log_std.exp() * torch.randn_like(mean)
        return self.decode(obs, z), mean, log_std

    def decode(self, obs, z=None):
        """a = tanh(D(s, z)), one action per state; without z, z ~ N(0, I) clipped to [-0.5, 0.5]."""
        if z is None:
            z = torch.randn(*obs.shape[:-1], self.latent, device=obs.device).clamp(-0.5, 0.5)
        return torch.tanh(self.decoder(torch.cat([obs, z], -1)))

    def decode_pre_tanh(self, obs, n: int):
        """n pre-tanh samples D(s, z) per state, z ~ N(0, I) clipped to [-0.5, 0.5]: (B, D) -> (B, n, A)."""
        z = torch.randn(obs.shape[0], n, self.latent, device=obs.device).clamp(-0.5, 0.5)
        return self.decoder(torch.cat([obs.unsqueeze(1).expand(-1, n, -1), z], -1))


def vae_loss(recon, actions, mean, log_std, kl_weight: float = 0.5):
    """L = ||a - G(s, z)||^2 + kl_weight * KL(N(mu, sigma) || N(0, I)), both means over batch and dimensions:
    KL = -1/2 mean(1 + log sigma^2 - mu^2 - sigma^2)."""
    recon_loss = F.mse_loss(recon, actions)
    kl = -0.5 * (1 + 2 * log_std - mean ** 2 - (2 * log_std).exp()).mean()
    return recon_loss + kl_weight * kl


def fit_behaviour_model(vae: VAE, batches, args: Args, run: Run) -> None:
    """--operator mu, before ICQ's updates: fit the VAE to the data's (s, a) for --behaviour-steps (Adam 1e-3,
    ICQ's batch), as the official ICQ_mu does first; it stays frozen afterwards."""
    from tqdm import tqdm

    optimizer = torch.optim.Adam(vae.parameters(), lr=1e-3)
    for step in tqdm(range(args.behaviour_steps), desc="behaviour model", unit="upd", mininterval=1.0,
                     disable=not sys.stderr.isatty() and os.environ.get("OFFRL_PROGRESS") != "1"):
        obs, actions = batches.sample(args.batch_size)[:2]
        recon, mean, log_std = vae(obs, actions)
        loss = vae_loss(recon, actions, mean, log_std)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    run.log(0, {"behaviour/vae_loss": loss})
    print(f"behaviour model: {args.behaviour_steps} updates, last loss {float(loss):.4g}", file=sys.stderr)


class SarsaBatches:
    """The dataset's transitions that have a next action (s, a, r, s', a', done) as tensors on the device.
    A row's a' is the next row's action; a timeout row (its successor starts another episode) and the rows
    after the last end have none and are left out; with drop_terminals, terminal rows too (the official loader)."""

    def __init__(self, data: dict, device: torch.device, normalize_states: bool, drop_terminals: bool, eps: float = 1e-3):
        n = len(data["rewards"])
        ends = data["terminals"] | data["timeouts"]
        last_end = np.flatnonzero(ends)[-1] if ends.any() else -1
        keep = ~data["timeouts"] & (np.arange(n) <= last_end)
        if drop_terminals:
            keep &= ~data["terminals"]
        rows = np.flatnonzero(keep)
        next_rows = np.minimum(rows + 1, n - 1)  # a terminal's a' is masked out of the target and its weights
        obs = data["observations"]
        mean = obs.mean(0) if normalize_states else np.zeros(obs.shape[1])
        std = obs.std(0) + eps if normalize_states else np.ones(obs.shape[1])
        float_tensor = lambda x: torch.as_tensor(np.asarray(x, np.float32), device=device)
        self.obs_mean, self.obs_std = float_tensor(mean), float_tensor(std)
        self.obs = (float_tensor(obs[rows]) - self.obs_mean) / self.obs_std
        self.next_obs = (float_tensor(data["next_observations"][rows]) - self.obs_mean) / self.obs_std
        self.actions, self.next_actions = float_tensor(data["actions"][rows]), float_tensor(data["actions"][next_rows])
        self.rewards, self.dones = float_tensor(data["rewards"][rows]), float_tensor(data["terminals"][rows])
        self.size, self.device = len(rows), device

    def sample(self, batch_size: int):
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        return (self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.next_actions[idx],
                self.dones[idx])


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging of every parameter: theta' <- (1 - tau) theta' + tau theta."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def critic_regression_step(nets: dict, obs, actions, target):
    """One Adam step of the critic on mean (Q(s, a) - y)^2; the loss and Q(s, a)."""
    q_data = nets["critic"](obs, actions)
    critic_loss = ((q_data - target) ** 2).mean()
    nets["critic_opt"].zero_grad(set_to_none=True)
    critic_loss.backward()
    nets["critic_opt"].step()
    return critic_loss, q_data


def weighted_bc_step(nets: dict, obs, actions, weights):
    """One Adam step of the actor on -mean(w log pi(a|s)), the weights fixed; the loss."""
    actor_loss = -(weights * nets["actor"].log_prob(obs, actions)).mean()
    nets["actor_opt"].zero_grad(set_to_none=True)
    actor_loss.backward()
    nets["actor_opt"].step()
    return actor_loss


def softmax_update(nets: dict, batch, args: Args) -> dict:
    """ICQ_softmax: the critic's weight from the batch softmax of Q'(s', a'); then the actor's from the batch
    softmax of the just-updated critic's advantage r + gamma Q(s', a') - Q(s, a)."""
    obs, actions, rewards, next_obs, next_actions, dones = batch
    with torch.no_grad():
        q_next = nets["critic_target"](next_obs, next_actions)
        target = icq_target(q_next, rewards, dones, args.gamma, args.beta, args.alpha)
    critic_loss, q_data = critic_regression_step(nets, obs, actions, target)
    with torch.no_grad():  # Q(s', a') and Q(s, a) in one forward
        q_next_online, q_now = nets["critic"](torch.cat([next_obs, obs]), torch.cat([next_actions, actions])).chunk(2)
        advantage = rewards + args.gamma * (1.0 - dones) * q_next_online - q_now
        weights = actor_weights(advantage, args.beta)
    actor_loss = weighted_bc_step(nets, obs, actions, weights)
    soft_update(nets["critic_target"], nets["critic"], args.tau)
    return {"critic_loss": critic_loss, "actor_loss": actor_loss, "q_data": q_data.mean(), "weight_max": weights.max(),
            "weight_ess": effective_sample_fraction(weights)}


@torch.no_grad()
def per_state_target_and_weights(nets: dict, batch, args: Args):
    """ICQ_mu's critic target y = r + gamma (1 - d) clamp(exp(Q'(s', a') / beta) / Z(s'), 0, 1) Q'(s', a'), its
    clamped weights, and the actor's weights exp(Q'(s, a) / beta) / Z(s): Z per state from the frozen behaviour
    model's actions, every Q from the target critic in one forward."""
    obs, actions, rewards, next_obs, next_actions, dones = batch
    n, k = len(obs), args.behaviour_samples
    states = torch.cat([next_obs, obs])
    tiled = states.repeat_interleave(k, 0)  # k rows per state, s' first
    q = nets["critic_target"](torch.cat([tiled, states]), torch.cat([nets["vae"].decode(tiled), next_actions, actions]))
    q_samples, q_given = q[:2 * n * k].view(2 * n, k), q[2 * n * k:]
    weight = per_state_weight(q_given, per_state_log_normaliser(q_samples, q_given, args.beta, args.data_action_copies),
                              args.beta)
    critic_weight = weight[:n].clamp(0.0, 1.0)
    return rewards + args.gamma * (1.0 - dones) * critic_weight * q_given[:n], critic_weight, weight[n:]


def mu_update(nets: dict, batch, args: Args) -> dict:
    """ICQ_mu: the per-state target and weights (taken before the critic step, as the code), then both steps."""
    obs, actions = batch[:2]
    target, critic_weight, weights = per_state_target_and_weights(nets, batch, args)
    critic_loss, q_data = critic_regression_step(nets, obs, actions, target)
    actor_loss = weighted_bc_step(nets, obs, actions, weights)
    soft_update(nets["critic_target"], nets["critic"], args.tau)
    return {"critic_loss": critic_loss, "actor_loss": actor_loss, "q_data": q_data.mean(), "weight_max": weights.max(),
            "weight_ess": effective_sample_fraction(weights), "critic_weight_mean": critic_weight.mean()}


def main(args: Args) -> dict:
    check_options(args)
    if args.operator not in ("softmax", "mu"):
        raise SystemExit(f"error: --operator {args.operator!r} is not offered; choose softmax or mu.")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.env and args.env.split("-")[-1][:1].isdigit():  # halfcheetah-2x3, ...: agents x joints each
        raise SystemExit(f"error: '{args.env}' is a multi-agent task: run algorithms/icq_ma.py.")
    set_seed(args.seed)
    device = pick_device(args.device)
    data = load_data(args)
    batches = SarsaBatches(data, device, args.normalize_states, args.drop_episode_ends)
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]

    critic = QNetwork(obs_dim, act_dim).to(device)
    critic_target = QNetwork(obs_dim, act_dim).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    actor = StateIndependentGaussianActor(obs_dim, act_dim).to(device)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.lr, fused=True)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.lr, weight_decay=args.actor_weight_decay, fused=True)
    nets = {"actor": actor, "critic": critic, "critic_target": critic_target, "actor_opt": actor_opt,
            "critic_opt": critic_opt}
    run = Run("icq", args)
    run.write_config(device, data)
    if args.operator == "mu":
        nets["vae"] = VAE(obs_dim, act_dim, 2 * act_dim).to(device)
        if not (args.resume and (run.dir / "checkpoint.pt").exists()):  # a resumed run's checkpoint holds it
            fit_behaviour_model(nets["vae"], batches, args, run)
        nets["vae"].requires_grad_(False)
    step = mu_update if args.operator == "mu" else softmax_update
    update = lambda _: step(nets, batches.sample(args.batch_size), args)
    return train(args, run, device, nets, update, actor, batches)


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
