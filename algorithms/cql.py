"""Conservative Q-Learning, CQL(H) on SAC for continuous actions.

Kumar, Zhou, Tucker, Levine 2020, "Conservative Q-Learning for Offline Reinforcement Learning",
https://arxiv.org/abs/2006.04779; official code https://github.com/aviralkumar2907/CQL.

Idea: offline Q-learning overestimates the value of actions the data never took, and the policy
exploits exactly those errors. CQL adds to the Bellman error a term that pushes Q down on actions
drawn from a wide proposal (uniform and the current policy) through a soft maximum, and up on the
dataset's actions, so the learned Q lower-bounds the policy's value where the data is thin:
    min_Q  alpha * E_s[ log sum_a exp Q(s, a) - E_{a~D} Q(s, a) ] + 1/2 E_D[(Q - B^pi Q_target)^2]
The actor is SAC's (tanh-Gaussian, automatic entropy tuning) on the conservative Q.

Defaults are CORL's re-run of the official code on D4RL v2 locomotion (configs/offline/cql/*/*_v2.yaml).
Where the official code departs from the paper, this script follows the code: the log-sum-exp is
estimated by importance sampling with 10 actions each from U(-1, 1), pi(.|s) and pi(.|s'), and the
actions drawn at s' are scored by Q(s, .) too (the paper samples only at s); alpha = 10 fixed (the
paper's Lagrange variant: `--lagrange`, target gap tau = 5 as the official launcher); the target has
no entropy term (`--backup-entropy` adds it).
Where CORL departs from the official code, this script follows CORL and says so here:
  - rewards are rescaled (r * 1000 / (max - min episode return), complete episodes only) only where
    CORL's config does it, which among locomotion tasks is hopper-medium (NORMALIZE_REWARD_TASKS);
    the official code never rescales (`--normalize-reward` / `--no-normalize-reward` force it);
  - the policy lr is 3e-5 and the entropy temperature log alpha learns at the policy lr (both as the
    official scripts; the official README says 1e-4: `--policy-lr 1e-4`);
  - no behaviour-cloning warm-up (the official code clones for 40k steps: `--warmup-steps 40000`);
  - log-std = s * raw + b with learnable s (init 1) and b (init -1), clamped to [-20, 2] (the official
    rlkit policy has a separate log-std head and no offset);
  - log alpha' starts at 1.0 (the official code: 0.0); `--max-backup` takes the min over critics and
    then the max over samples (the official code: max per critic, then min);
  - actor: hidden layers keep PyTorch's default init, output layer Xavier gain 1e-2 with zero bias;
    critics: orthogonal init (gain sqrt 2, output 1e-2), zero biases. 3 hidden layers of 256 each.
Data convention: timeouts (time-limit ends) bootstrap, terminals do not (done = terminal only).
Actions recorded unclipped (the `*-unclipped` kinds, mjrl's convention) are clipped to the action space on load.

Speed: both critics are one batched module, and every Q-value of an update (the data action and
the 30 sampled actions at each state, 31 x batch pairs per critic) is one batched forward; the
actor runs once on s and once on s' and all its samples come from those two distributions; one
backward and one Adam step per update; no host syncs outside log steps. `--precision bf16` runs the
hidden layers under bfloat16 autocast with fp32 master weights; each critic's output layer, the
target and the losses stay in fp32 (bf16 resolves a Q of about 100 only to 0.5).

Results: benchmark/results/cql.md.

    python algorithms/cql.py --env hopper --dataset medium
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class Args:
    # integer options whose help gives 0 a meaning (every other size or count must be >= 1)
    may_be_zero: ClassVar[tuple[str, ...]] = ("warmup_steps",)
    policy_lr: float = 3e-5
    """actor and entropy-temperature learning rate (CORL / official scripts; the official README: 1e-4)"""
    critic_lr: float = 3e-4
    """critic learning rate (also the Lagrange multiplier's)"""
    gamma: float = 0.99
    """discount"""
    tau: float = 5e-3
    """target network soft-update rate"""
    hidden: int = 256
    """width of the 3 hidden layers of actor and critics"""
    cql_alpha: float = 10.0
    """alpha, the weight of the conservative term (with --lagrange: its scale)"""
    cql_n_actions: int = 10
    """actions sampled from each of U(-1,1), pi(.|s), pi(.|s') per state"""
    cql_temp: float = 1.0
    """temperature of the log-sum-exp"""
    importance_sample: bool = True
    """subtract log-densities of the proposals (uniform, pi) inside the log-sum-exp"""
    lagrange: bool = False
    """learn alpha' >= 0 so the conservative gap stays at --target-gap (the paper's CQL-Lagrange)"""
    target_gap: float = 5.0
    """tau of the Lagrange variant: the gap E[logsumexp Q] - E[Q(s, a_data)] it aims for (official launcher: 5)"""
    max_backup: bool = False
    """target = max over cql_n_actions samples at s' of min Q_target (the official code's max-Q backup)"""
    backup_entropy: bool = False
    """subtract alpha * log pi(a'|s') in the target (SAC's soft backup)"""
    warmup_steps: int = 0
    """steps in which the actor maximises log pi(a_data|s) instead of Q (CORL 0; the official code 40000)"""
    normalize_reward: bool | None = None
    """r * 1000 / (return range of the complete episodes); unset: as CORL's config for the task (hopper-medium only)"""
    normalize_states: bool = True
    """standardise states with the dataset's mean and std"""
    # common options: the same name and meaning in every script
    env: str | None = None
    """hopper, halfcheetah, walker2d or ant (gymnasium MuJoCo v5); unset: hopper, or a Minari dataset's own env"""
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
    batch_size: int = 256
    """minibatch size"""
    precision: str = "fp32"
    """fp32; bf16 (autocast, fp32 master weights); or auto: bf16 where it is fast (CUDA, or a CPU listing
    amx_bf16 or avx512_bf16), else fp32"""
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


class Batches:
    """The dataset as tensors on the device, sampled uniformly at random on the device."""

    def __init__(self, data: dict, device: torch.device, normalize_states: bool, eps: float = 1e-3):
        mean = data["observations"].mean(0) if normalize_states else np.zeros(data["observations"].shape[1])
        std = data["observations"].std(0) + eps if normalize_states else np.ones(data["observations"].shape[1])
        self.obs_mean = torch.as_tensor(mean, dtype=torch.float32, device=device)
        self.obs_std = torch.as_tensor(std, dtype=torch.float32, device=device)
        float_tensor = lambda x: torch.as_tensor(np.asarray(x, np.float32), device=device)
        self.obs = (float_tensor(data["observations"]) - self.obs_mean) / self.obs_std
        self.next_obs = (float_tensor(data["next_observations"]) - self.obs_mean) / self.obs_std
        self.actions, self.rewards = float_tensor(data["actions"]), float_tensor(data["rewards"])
        self.dones = float_tensor(data["terminals"])
        self.size, self.device = len(self.rewards), device

    def sample(self, batch_size: int):
        """(s, a, r, s', done) with done = true termination only (timeouts still bootstrap)."""
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        return self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx]


# CORL's configs rescale rewards for these (env, dataset) tasks only (normalize_reward: true in *_v2.yaml)
NORMALIZE_REWARD_TASKS = {("hopper", "medium")}


def complete_episode_returns(data: dict, max_episode_steps: int) -> np.ndarray:
    """Returns of the complete episodes: those that end in a terminal or run the env's full time limit.
    An episode closed by a timeout before the limit is a cut of the data (the end of a collection part,
    or of the file), not an episode, and would set a spurious minimum. In an original D4RL file the loader
    dropped each timeout step, so a full-length episode there holds `max_episode_steps - 1` rows."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    starts = np.r_[0, ends[:-1] + 1]
    cumulative = np.r_[0.0, np.cumsum(data["rewards"], dtype=np.float64)]
    full_length = max_episode_steps - bool(data.get("attrs", {}).get("timeout_step_dropped", False))
    complete = data["terminals"][ends] | (ends - starts + 1 >= full_length)
    return (cumulative[ends + 1] - cumulative[starts])[complete]


def normalize_rewards(data: dict, max_episode_steps: int, scale: float = 1000.0) -> float:
    """r <- r * scale / (max return - min return) over complete episodes (CORL's `modify_reward`); the factor."""
    returns = complete_episode_returns(data, max_episode_steps)
    if len(returns) < 2 or returns.max() == returns.min():
        raise DataError(f"reward normalisation needs two complete episodes of different returns, the data has "
                        f"{len(returns)}; pass --no-normalize-reward.")
    factor = scale / (returns.max() - returns.min())
    data["rewards"] = (data["rewards"] * factor).astype(np.float32)
    return float(factor)


class EnsembleLinear(nn.Module):
    """`n` independent linear layers in one batched matmul: (n, N, d_in) -> (n, N, d_out); nn.Linear's init."""

    def __init__(self, n: int, d_in: int, d_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleQ(nn.Module):
    """n critics Q_j(s, a) in one batched module: obs (B, D), actions (B, A) or (B, N, A) -> (n, B) or (n, B, N).
    The output layer runs in fp32 outside any bf16 autocast, so Q and the TD error keep fp32 precision."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple, n: int = 2):
        super().__init__()
        dims = [obs_dim + act_dim, *hidden, 1]
        self.layers = nn.ModuleList(EnsembleLinear(n, a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.n = n

    def forward(self, obs, actions):
        squeeze = actions.dim() == 2
        if squeeze:
            actions = actions.unsqueeze(1)
        B, N, _ = actions.shape
        x = torch.cat([obs.unsqueeze(1).expand(B, N, obs.shape[-1]), actions], -1).reshape(1, B * N, -1)
        x = x.expand(self.n, -1, -1)
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        with torch.autocast(x.device.type, enabled=False):
            q = self.layers[-1](x.float()).reshape(self.n, B, N)
        return q[..., 0] if squeeze else q


def orthogonal_init_(critic: EnsembleQ) -> EnsembleQ:
    """CORL's critic init: each member's hidden weights orthogonal with gain sqrt 2, the output's 1e-2, biases 0."""
    for i, layer in enumerate(critic.layers):
        for w in layer.weight:  # each member's (d_in, d_out) matrix
            nn.init.orthogonal_(w, gain=math.sqrt(2) if i < len(critic.layers) - 1 else 1e-2)
        nn.init.zeros_(layer.bias)
    return critic


class TanhGaussianActor(nn.Module):
    """pi(a|s) = tanh(N(mu(s), sigma(s)^2)), 3 hidden layers; log sigma = s * raw + b with learnable scalars
    s (init 1) and b (init -1), clamped to [-20, 2] (CORL's parameterisation)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 2 * act_dim))
        nn.init.xavier_uniform_(self.net[-1].weight, gain=1e-2)
        nn.init.zeros_(self.net[-1].bias)
        self.log_std_scale = nn.Parameter(torch.ones(()))
        self.log_std_offset = nn.Parameter(torch.full((), -1.0))

    def dist(self, obs):
        mu, raw = self.net(obs).float().chunk(2, -1)
        return mu, (self.log_std_scale * raw + self.log_std_offset).clamp(-20.0, 2.0)

    @staticmethod
    def log_prob_pre_tanh(u, mu, log_std):
        """log pi(tanh u) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2), the latter in softplus form."""
        gauss = (-0.5 * ((u - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return gauss - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)

    def sample(self, obs, n: int | None = None):
        """Reparameterised samples: (B, A) and log pi (B,), or with n: (B, n, A) and (B, n)."""
        mu, log_std = self.dist(obs)
        if n is not None:
            mu, log_std = mu.unsqueeze(1).expand(-1, n, -1), log_std.unsqueeze(1).expand(-1, n, -1)
        u = mu + log_std.exp() * torch.randn_like(mu)
        return torch.tanh(u), self.log_prob_pre_tanh(u, mu, log_std)

    def log_prob(self, obs, actions):
        mu, log_std = self.dist(obs)
        u = torch.atanh(actions.clamp(-1 + 1e-6, 1 - 1e-6))
        return self.log_prob_pre_tanh(u, mu, log_std)

    def forward(self, obs):
        """The deterministic action used for evaluation: tanh(mu(s))."""
        return torch.tanh(self.dist(obs)[0])


class Multipliers(nn.Module):
    """log alpha (SAC entropy temperature, init 0) and log alpha' (CQL-Lagrange multiplier, init 1 as CORL;
    the official code starts it at 0)."""

    def __init__(self):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.log_alpha_prime = nn.Parameter(torch.ones(()))

    def alpha_prime(self):
        return self.log_alpha_prime.exp().clamp(0.0, 1e6)


def cql_penalty(q_data, q_rand, q_curr, q_next, logp_curr, logp_next, act_dim: int, temp: float = 1.0,
                importance_sample: bool = True):
    """The CQL(H) regulariser per critic, averaged over the batch:
        E_s[ temp * log sum_a exp(Q(s, a) / temp) ] - E_{(s,a)~D}[Q(s, a)],
    with the log-sum-exp over 3N proposal samples, each divided by its proposal density when
    importance sampling: Q - log U(a) = Q + |A| log 2 for uniform actions, Q - log pi(a|.) for policy
    actions (N cancels out of the argmin, as in the official code). Shapes: q_* (n, B[, N]), logp_* (B, N)."""
    if importance_sample:
        q_proposals = torch.cat([q_rand - math.log(0.5 ** act_dim), q_next - logp_next, q_curr - logp_curr], -1)
    else:
        q_proposals = torch.cat([q_rand, q_data.unsqueeze(-1), q_next, q_curr], -1)
    return (temp * torch.logsumexp(q_proposals / temp, -1) - q_data).mean(-1)  # (n,)


def td_target(q_target_next, rewards, dones, gamma: float, logp_next=None, alpha=None, max_backup: bool = False):
    """y = r + gamma (1 - d) [min_j Q'_j(s', a') - alpha log pi(a'|s')]; with max_backup, a' are N samples and
    the max over them of min_j Q'_j is taken (its log pi with it). q_target_next: (n, B) or (n, B, N)."""
    q = q_target_next.min(0).values
    if max_backup:
        q, best = q.max(-1)
        if logp_next is not None:
            logp_next = logp_next.gather(-1, best.unsqueeze(-1)).squeeze(-1)
    if alpha is not None:
        q = q - alpha * logp_next
    return rewards + gamma * (1.0 - dones) * q


def lagrange_loss(alpha_prime, gap, target_gap: float, cql_alpha: float):
    """Dual step of CQL-Lagrange: max_{alpha' >= 0} alpha' * cql_alpha * (gap - target_gap), i.e. minimise the
    negative (mean over critics); alpha' grows while the gap exceeds its target."""
    return -(alpha_prime * cql_alpha * (gap.detach() - target_gap)).mean()


@contextlib.contextmanager
def frozen(module: nn.Module):
    """Inside, what is computed through `module` sends no gradient to its parameters (only to its inputs)."""
    flags = [p.requires_grad for p in module.parameters()]
    module.requires_grad_(False)
    try:
        yield module
    finally:
        for p, flag in zip(module.parameters(), flags):
            p.requires_grad_(flag)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging of every parameter: theta' <- (1 - tau) theta' + tau theta."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def autocast_for(precision: str, device: torch.device):
    """A context factory: bfloat16 autocast for --precision bf16 (fp32 master weights), a no-op for fp32."""
    if precision not in ("fp32", "bf16"):
        raise SystemExit(f"error: unknown --precision '{precision}'; choose fp32 or bf16.")
    if precision == "bf16":
        return lambda: torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext


def cpu_flags() -> set[str]:
    """The CPU's feature flags as Linux lists them in /proc/cpuinfo (empty elsewhere)."""
    info = Path("/proc/cpuinfo")
    first = info.read_text().split("\n\n")[0] if info.exists() else ""
    return {flag for line in first.splitlines() if line.startswith("flags") for flag in line.split(":", 1)[1].split()}


def pick_precision(name: str, device: torch.device) -> str:
    """--precision auto: bf16 where bfloat16 is fast (CUDA with bf16 support; a CPU that lists amx_bf16 or
    avx512_bf16), fp32 elsewhere (a CPU without them emulates bfloat16, many times slower than fp32)."""
    if name != "auto":
        return name
    if device.type == "cuda":
        fast = torch.cuda.is_bf16_supported()
        why = f"{torch.cuda.get_device_name(device)} {'has' if fast else 'lacks'} bf16"
    else:
        found = sorted(cpu_flags() & {"amx_bf16", "avx512_bf16"})
        fast = bool(found)
        why = f"the CPU lists {' and '.join(found)}" if fast else "the CPU lists neither amx_bf16 nor avx512_bf16"
    choice = "bf16" if fast else "fp32"
    print(f"--precision auto: {choice} ({why})", file=sys.stderr, flush=True)
    return choice


def scale_rewards_as_corl(args: Args, data: dict) -> None:
    """--normalize-reward: unset, CORL's per-task choice (NORMALIZE_REWARD_TASKS; a file that does not record
    its kind: off); on, the rewards are rescaled in place so the complete episodes' return range is 1000."""
    kind = dataset_kind(args, data)
    if args.normalize_reward is None:
        args.normalize_reward = (args.env, kind) in NORMALIZE_REWARD_TASKS
    if args.normalize_reward:
        import gymnasium as gym

        factor = normalize_rewards(data, gym.spec(ENVS[args.env][0]).max_episode_steps)
        print(f"rewards scaled by {factor:.4g} (the complete episodes' return range is now 1000)", file=sys.stderr)


def cql_networks(obs_dim: int, act_dim: int, args: Args, device: torch.device):
    """The actor, the twin critics and their target, the multipliers, and one Adam over all of them (the actor
    and log alpha at --policy-lr, the critics and log alpha' at --critic-lr), built in this order."""
    actor = TanhGaussianActor(obs_dim, act_dim, args.hidden).to(device)
    critic = orthogonal_init_(EnsembleQ(obs_dim, act_dim, (args.hidden,) * 3)).to(device)
    critic_target = EnsembleQ(obs_dim, act_dim, (args.hidden,) * 3).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    multipliers = Multipliers().to(device)
    optimizer = torch.optim.Adam([{"params": [*actor.parameters(), multipliers.log_alpha], "lr": args.policy_lr},
                                  {"params": [*critic.parameters(), multipliers.log_alpha_prime],
                                   "lr": args.critic_lr}], fused=True)
    return actor, critic, critic_target, multipliers, optimizer


def sac_actor_losses(actor: TanhGaussianActor, critic: EnsembleQ, multipliers: Multipliers, obs, actions, a_pi,
                     logp_pi, alpha, step: int, warmup_steps: int):
    """SAC's actor loss min_phi E_s[alpha log pi(a|s) - min_j Q_j(s, a)], a ~ pi(.|s), critics frozen (in the
    warm-up log pi(a_data|s) takes Q's place), and the entropy temperature's loss
    min_alpha E[-alpha (log pi(a|s) + target entropy)], target entropy -|A|. a_pi, logp_pi: (B, 1 + N[, A])."""
    if step < warmup_steps:
        actor_loss = (alpha * logp_pi[:, 0] - actor.log_prob(obs, actions)).mean()
    else:
        with frozen(critic):
            actor_loss = (alpha * logp_pi[:, 0] - critic(obs, a_pi[:, 0]).min(0).values).mean()
    target_entropy = -float(actions.shape[-1])
    alpha_loss = -(multipliers.log_alpha * (logp_pi[:, 0].detach() + target_entropy)).mean()
    return actor_loss, alpha_loss


def cql_proposals(actions, a_pi, a_next, n_actions: int):
    """The actions every critic value of an update is taken at, per state (B, 1 + 3N, A): the data action, N
    uniform in [-1, 1], N from pi(.|s) and N from pi(.|s') (the policy samples detached)."""
    uniform = torch.rand(actions.shape[0], n_actions, actions.shape[-1], device=actions.device) * 2 - 1
    return torch.cat([actions.unsqueeze(1), uniform, a_pi[:, 1:].detach(), a_next[:, 1:].detach()], 1)


def conservative_critic_loss(q_values, target, logp_pi, logp_next, multipliers: Multipliers, act_dim: int,
                             args: Args):
    """The critics' loss sum_j ( E_D[(Q_j - y)^2] + alpha gap_j ), gap_j the CQL(H) term, from Q at the
    cql_proposals actions, q_values (2, B, 1 + 3N); with --lagrange alpha' cql_alpha (gap_j - target_gap) in
    place of alpha gap_j, and the multiplier's dual loss. Returns the loss, the dual loss (0 without --lagrange),
    the gap (2,), Q at the data actions (2, B) and what to log for the multiplier."""
    n_actions = args.cql_n_actions
    q_data, q_rand, q_curr, q_next_actions = q_values.split([1, n_actions, n_actions, n_actions], -1)  # (2, B, .)
    q_data = q_data.squeeze(-1)
    bellman = ((q_data - target) ** 2).mean(-1)  # per critic: E_D[(Q - y)^2]
    gap = cql_penalty(q_data, q_rand, q_curr, q_next_actions, logp_pi[:, 1:].detach(), logp_next[:, 1:].detach(),
                      act_dim, args.cql_temp, args.importance_sample)
    if args.lagrange:
        alpha_prime = multipliers.alpha_prime()
        conservative = alpha_prime.detach() * args.cql_alpha * (gap - args.target_gap)
        alpha_prime_loss = lagrange_loss(alpha_prime, gap, args.target_gap, args.cql_alpha)
        multiplier_metrics = {"alpha_prime": alpha_prime.detach()}
    else:
        conservative, alpha_prime_loss, multiplier_metrics = args.cql_alpha * gap, 0.0, {}
    return (bellman + conservative).sum(), alpha_prime_loss, gap, q_data, multiplier_metrics


def main(args: Args) -> dict:
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    set_seed(args.seed)
    device = pick_device(args.device)
    args.precision = pick_precision(args.precision, device)
    autocast = autocast_for(args.precision, device)
    data = load_data(args)
    scale_rewards_as_corl(args, data)
    batches = Batches(data, device, args.normalize_states)
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    actor, critic, critic_target, multipliers, optimizer = cql_networks(obs_dim, act_dim, args, device)
    n_actions = args.cql_n_actions
    run = Run("cql", args)
    run.write_config(device, data)

    def update(step: int) -> dict:
        obs, actions, rewards, next_obs, dones = batches.sample(args.batch_size)
        with autocast():
            # the actor once on s and once on s': 1 + N samples from each distribution
            a_pi, logp_pi = actor.sample(obs, 1 + n_actions)
            a_next, logp_next = actor.sample(next_obs, 1 + n_actions)
            alpha = multipliers.log_alpha.exp().detach()
            actor_loss, alpha_loss = sac_actor_losses(actor, critic, multipliers, obs, actions, a_pi, logp_pi, alpha,
                                                      step, args.warmup_steps)
            with torch.no_grad():
                if args.max_backup:
                    q_next, logp_backup = critic_target(next_obs, a_next[:, 1:]), logp_next[:, 1:]
                else:
                    q_next, logp_backup = critic_target(next_obs, a_next[:, 0]), logp_next[:, 0]
                target = td_target(q_next, rewards, dones, args.gamma, logp_backup,
                                   alpha if args.backup_entropy else None, args.max_backup)
            # every critic value of the update in one batched forward (2, B, 1 + 3N)
            q_values = critic(obs, cql_proposals(actions, a_pi, a_next, n_actions))
            critic_loss, alpha_prime_loss, gap, q_data, multiplier_metrics = conservative_critic_loss(
                q_values, target, logp_pi, logp_next, multipliers, act_dim, args)
        optimizer.zero_grad(set_to_none=True)
        (critic_loss + actor_loss + alpha_loss + alpha_prime_loss).backward()  # the four losses touch disjoint parameters
        optimizer.step()
        soft_update(critic_target, critic, args.tau)
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "cql_gap": gap.mean(), "q_data": q_data.mean(),
                "alpha": alpha} | multiplier_metrics

    modules = {"actor": actor, "critic": critic, "critic_target": critic_target, "multipliers": multipliers,
               "optimizer": optimizer}
    return train(args, run, device, modules, update, actor, batches)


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
