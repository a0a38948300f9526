"""ICQ-MA: Implicit Constraint Q-learning for offline multi-agent RL, on multi-agent MuJoCo.

Yang, Ma, Li, Zheng, Zhang, Huang, Zhao 2021 (NeurIPS), "Believe What You See: Implicit Constraint Approach for
Offline Multi-Agent Reinforcement Learning", https://arxiv.org/abs/2106.03400; official code
https://github.com/YiqinYang/ICQ (`ICQ-MA/`: learners/offpg_learner.py, modules/mixers/qmix.py). The single-agent
method is algorithms/icq.py. Results: benchmark/results/icq_ma.md.

Idea: ICQ's implicit constraint (evaluate only the data's own actions, weight the target by the behaviour-
regularised optimal policy's importance ratio) applied to a team: per-agent critics mixed linearly into Q_tot,
a critic target that never queries an unseen joint action, and decentralised actors, each cloning its own
actions weighted by its counterfactual advantage. With k(s) the mixer's weights (>= 0, summing to 1 over agents):
    Q_tot = sum_i k_i(s) Q^i(s, o^i, a^i),   L_Q = mean (Q_tot - G^lambda)^2 over the segment positions,
    G^lambda the TD(lambda) returns of y = N softmax_batch(Q_tot'(s, a) / beta_Q) Q_tot'(s, a)
    L_pi = -mean( k_i(s) N softmax_batch(A^i / beta_pi) log pi_i(a^i | o^i) ),
    A^i = Q^i(s, o^i, a^i) - E_{a ~ pi_i} Q^i(s, o^i, a)   (the counterfactual baseline)
Defaults follow the official code: the QMixer's linear form k(s) = |W_1(s)| |w(s)| normalised (embed 32);
per-agent critics 256-256 (here one batched ensemble); beta_Q 1000 (no clamp), beta_pi 0.1; lambda 0.75 and
gamma 0.99 (hard-coded in the learner; its config's 0.8 is unused); RMSprop (alpha 0.99, eps 1e-5), lr 5e-4 for
the actors, 1e-4 for the critics and mixer; gradient norm clip 20; targets copied every 600 updates.
`--mixer none`: independent learners (each Q^i on the team reward, k_i = 1). `--decentralised-bc`: the baseline,
each actor by maximum likelihood on its own observation and action (the same actors, optimiser and batches).
Where this departs from ICQ-MA/ (SMAC, discrete actions; no flag restores these):
  - Gaussian actors on the current local observation with icq.py's state-independent log-std in [-6, 0] (the
    code: a GRU over the history, a softmax over discrete actions, epsilon-uniform exploration mixed into the
    baseline and log pi); the baseline averages `--n-baseline-samples` 10 draws of the agent's own policy (the
    code sums over the discrete actions); evaluation uses the deterministic means (the code samples);
  - unshared per-agent critics Q^i(s, o^i, a^i) (the code: one network over state, observation and a one-hot
    agent id, with a dueling head);
  - segments of `--segment-len` 10 transitions from a uniform start instead of whole episodes, one critic and
    one actor step per update over every position (the code: T - 1 critic steps per actor step); a target
    copy every 600 updates thus spans 32 x 10 positions a step, ten times the code's per-timestep steps;
  - both batch softmaxes group the rows at the same segment position (the code: the same timestep of its 32
    episodes) and leave out rows past a trajectory's end, N counting the rows left (the code pads, N = 32);
  - the temperatures were set for SMAC's returns (at most about 20); `--critic-beta` and `--actor-beta` rescale
    them to MuJoCo's; train/target_weight_max and train/actor_ess (Kish's effective sample size of the actors'
    weights: the batch size when uniform, 1 when one-hot) show whether the weights collapse.
Data convention: the env's single-agent dataset factorised with MaMuJoCo's own maps into each agent's local
observation and action, the global state (the single-agent observation) and the team reward; terminals do not
bootstrap; a segment that reaches a timeout bootstraps from the trajectory's last state-action. Evaluation runs the
MaMuJoCo env, each actor on the same factorisation of the single-agent observation (the inputs it trained on;
MaMuJoCo's own local observations differ: Walker2d's are not velocity-clipped as Walker2d-v5's). Ant is not offered:
MaMuJoCo's Ant observes contact forces this project's Ant data does not record. Unclipped actions (the `*-unclipped`
kinds) are clipped to the action space on load.

    python algorithms/icq_ma.py --env halfcheetah-2x3 --dataset medium
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class Args:
    mixer: str = "linear"
    """linear (the official QMixer's k(s), Q_tot = sum_i k_i Q^i) or none (independent learners)"""
    critic_beta: float = 1000.0
    """temperature of the critic target's batch softmax (the official config's beta)"""
    actor_beta: float = 0.1
    """temperature of the actors' advantage softmax (the official learner's)"""
    td_lambda: float = 0.75
    """lambda of the critic's TD(lambda) target (hard-coded in the official learner; its config's 0.8 is unused)"""
    gamma: float = 0.99
    """discount"""
    segment_len: int = 10
    """transitions per sampled segment for TD(lambda) (the official code uses whole SMAC episodes)"""
    critic_lr: float = 1e-4
    """RMSprop learning rate of the critics and the mixer"""
    actor_lr: float = 5e-4
    """RMSprop learning rate of the actors"""
    target_update_every: int = 600
    """copy the critics and the mixer into their targets every this many updates"""
    n_baseline_samples: int = 10
    """actor samples for the counterfactual baseline E_{a ~ pi_i} Q^i(s, o^i, a)"""
    decentralised_bc: bool = False
    """the baseline: decentralised behaviour cloning, each agent's Gaussian actor fitted to its own actions on its
    local observation by maximum likelihood (no critic, no mixer, no weights)"""
    # common options: the same name and meaning in every script
    env: str | None = "halfcheetah-2x3"
    """a MaMuJoCo task: halfcheetah-2x3, hopper-3x1 or walker2d-2x3 (the data: the single-agent env's)"""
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
    """segments per minibatch (the batch softmaxes estimate Z over them at each segment position)"""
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


# task -> (MaMuJoCo scenario, agent partition); Ant is left out: MaMuJoCo's Ant observes contact forces
# (105 dims) that this project's Ant-v5 data (27 dims) does not record
MA_TASKS = {"halfcheetah-2x3": ("HalfCheetah", "2x3"), "hopper-3x1": ("Hopper", "3x1"), "walker2d-2x3": ("Walker2d", "2x3")}


class Factorisation:
    """Which entries of the global state (the single-agent observation) each agent observes, and which action
    entries it controls, read off the env's own maps (map_global_state_to_local_observations and
    map_global_action_to_local_actions) by probing them with distinct values: both are selections."""

    def __init__(self, task: str):
        from gymnasium_robotics import mamujoco_v1

        scenario, partition = MA_TASKS[task]
        env = mamujoco_v1.parallel_env(scenario, partition)
        maps = env.unwrapped
        self.agents = list(maps.possible_agents)
        single = maps.single_agent_env
        obs_dim, act_dim = single.observation_space.shape[0], single.action_space.shape[0]
        local_obs = maps.map_global_state_to_local_observations(np.arange(1.0, obs_dim + 1))
        local_act = maps.map_global_action_to_local_actions(np.arange(1.0, act_dim + 1))
        self.obs_index = [np.rint(local_obs[a]).astype(int) - 1 for a in self.agents]
        self.act_index = [np.rint(local_act[a]).astype(int) - 1 for a in self.agents]
        self.obs_dim, self.act_dim, self.env = obs_dim, act_dim, env
        self.max_obs, self.max_act = max(map(len, self.obs_index)), max(map(len, self.act_index))

    def local(self, global_values, index, width: int):
        """(..., D) global -> (n_agents, ..., width): each agent's entries, zero-padded to the widest agent's."""
        out = global_values.new_zeros(len(index), *global_values.shape[:-1], width)
        for i, idx in enumerate(index):
            out[i, ..., :len(idx)] = global_values[..., torch.as_tensor(idx, device=global_values.device)]
        return out

    def action_mask(self, device):
        mask = torch.zeros(len(self.act_index), self.max_act, device=device)
        for i, idx in enumerate(self.act_index):
            mask[i, :len(idx)] = 1.0
        return mask


class EnsembleLinear(nn.Module):
    """`n` independent linear layers in one batched matmul: (n, N, d_in) -> (n, N, d_out); nn.Linear's init."""

    def __init__(self, n: int, d_in: int, d_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """One MLP per agent, batched: (n, ..., d_in) -> (n, ..., d_out), ReLU hidden layers."""

    def __init__(self, n: int, d_in: int, hidden, d_out: int):
        super().__init__()
        dims = [d_in, *hidden, d_out]
        self.layers = nn.ModuleList(EnsembleLinear(n, a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x):
        shape = x.shape[:-1]
        x = x.reshape(shape[0], -1, x.shape[-1])
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        return self.layers[-1](x).reshape(*shape, -1)


class LinearMixer(nn.Module):
    """Q_tot(s) = sum_i k_i(s) Q^i with k(s) = |W_1(s)| |w_final(s)| normalised over agents (the official QMixer used
    linearly: non-negative weights summing to 1, no state bias, as its forward)."""

    def __init__(self, state_dim: int, n_agents: int, embed: int = 32):
        super().__init__()
        self.hyper_w_1, self.hyper_w_final = nn.Linear(state_dim, embed * n_agents), nn.Linear(state_dim, embed)
        self.n_agents, self.embed = n_agents, embed

    def k(self, states):
        """(..., S) -> (n_agents, ...) weights >= 0 that sum to 1 over agents."""
        w1 = self.hyper_w_1(states).abs().unflatten(-1, (self.n_agents, self.embed))
        k = (w1 @ self.hyper_w_final(states).abs().unsqueeze(-1)).squeeze(-1)
        return (k / k.sum(-1, keepdim=True)).movedim(-1, 0)


def td_lambda_returns(rewards, terminals, transition, has_row, target_q, gamma: float, lam: float):
    """lambda-returns over segments (G, B, L): G_t = lam gamma G_{t+1} + r_t + (1 - lam) gamma (1 - d_t) Q'_{t+1}
    (pymarl's build_td_lambda_targets). target_q (G, B, L + 1); `transition[b, t]`: step t is a real transition;
    `has_row[b, t]`: position t holds a state-action of the same trajectory. Where a segment runs into a
    trajectory's timeout, the last row only bootstraps (G_t = Q'_t); past an end everything is 0."""
    G, B, L = rewards.shape
    ret = torch.zeros_like(target_q)
    ret[..., L] = target_q[..., L] * has_row[:, L]
    for t in reversed(range(L)):
        step = lam * gamma * ret[..., t + 1] + rewards[..., t] + (1 - lam) * gamma * (1 - terminals[:, t]) * target_q[..., t + 1]
        bootstrap_only = has_row[:, t] & ~transition[:, t]
        ret[..., t] = torch.where(transition[:, t], step, torch.where(bootstrap_only, target_q[..., t], 0.0))
    return ret[..., :L]


def masked_batch_softmax(values, mask):
    """N * softmax over the valid entries of the batch dimension (the last), N their count, per leading row."""
    n = mask.sum(-1, keepdim=True)
    return n * F.softmax(values.masked_fill(~mask, float("-inf")), dim=-1).nan_to_num(0.0)


def effective_sample_size(weights, mask):
    """Kish's (sum w)^2 / sum w^2 over the batch dimension of the actors' weights (n_agents, B, L), the mean over
    agents and the segment positions with a real transition: B for uniform weights, 1 for a one-hot (argmax) row."""
    ess = weights.sum(1) ** 2 / (weights ** 2).sum(1).clamp_min(1e-12)  # (n_agents, L)
    live = mask.any(0).expand_as(ess)
    return (ess * live).sum() / live.sum().clamp_min(1)


class SegmentBatch(NamedTuple):
    """A batch of B segments of L transitions and the state-action after them: states (B, L + 1, S), local_obs and
    local_act (n_agents, B, L + 1, .), rewards and terminals (B, L); transition (B, L): step t is a real transition;
    has_row (B, L + 1): position t holds a state-action of the segment's trajectory."""
    states: torch.Tensor
    local_obs: torch.Tensor
    local_act: torch.Tensor
    rewards: torch.Tensor
    terminals: torch.Tensor
    transition: torch.Tensor
    has_row: torch.Tensor


class AgentSegments:
    """The factorised data on the device: per row the global state, each agent's local observation and action, the
    team reward, and trajectory bounds; a batch is B segments of L transitions plus the state-action after them."""

    def __init__(self, data: dict, fact: Factorisation, device: torch.device, length: int):
        ends = np.flatnonzero(data["terminals"] | data["timeouts"])
        n = ends[-1] + 1
        starts = np.r_[0, ends[:-1] + 1]
        lengths = ends - starts + 1
        on_device = lambda x, dtype=torch.float32: torch.as_tensor(np.asarray(x), dtype=dtype, device=device)
        self.states, actions = on_device(data["observations"][:n]), on_device(data["actions"][:n])
        self.local_obs = fact.local(self.states, fact.obs_index, fact.max_obs)  # (n_agents, N, max_obs)
        self.local_act = fact.local(actions, fact.act_index, fact.max_act)
        self.rewards, self.terminals = on_device(data["rewards"][:n]), on_device(data["terminals"][:n])
        self.traj_end = on_device(np.repeat(ends + 1, lengths), torch.long)
        # the last row of a timeout-closed trajectory has no next action: a state-action to bootstrap from, not a transition
        self.last_transition = on_device(np.repeat(ends + data["terminals"][ends].astype(int), lengths), torch.long)
        self.size, self.length, self.device = n, length, device

    def sample(self, batch_size: int):
        first = torch.randint(0, self.size, (batch_size,), device=self.device)
        idx = first.unsqueeze(1) + torch.arange(self.length + 1, device=self.device)  # (B, L + 1)
        has_row = idx < self.traj_end[first].unsqueeze(1)
        transition = (idx < self.last_transition[first].unsqueeze(1))[:, :-1]
        idx = torch.minimum(idx, self.traj_end[first].unsqueeze(1) - 1)
        return SegmentBatch(self.states[idx], self.local_obs[:, idx], self.local_act[:, idx], self.rewards[idx[:, :-1]],
                        self.terminals[idx[:, :-1]] * transition, transition, has_row)


class AgentActors(nn.Module):
    """Per-agent Gaussian actors on the local observation only: N(tanh(mu_i(o_i)), sigma_i^2), state-independent
    log-std -6 + 6 sigmoid(theta_i) as the single-agent actor; padded action entries are masked out of log pi."""

    def __init__(self, n_agents: int, obs_dim: int, act_dim: int, act_mask, hidden=(256, 256)):
        super().__init__()
        self.net = EnsembleMLP(n_agents, obs_dim, hidden, act_dim)
        self.log_std_logits = nn.Parameter(torch.zeros(n_agents, act_dim))
        self.register_buffer("act_mask", act_mask)  # (n_agents, A): 1 on each agent's own action entries

    def per_agent(self, v, like):
        """(n_agents, A) -> broadcastable against `like` (n_agents, ..., A)."""
        return v.view(v.shape[0], *([1] * (like.dim() - 2)), v.shape[-1])

    def mean(self, local_obs):
        """(n_agents, ..., O) -> (n_agents, ..., A)."""
        mu = torch.tanh(self.net(local_obs))
        return mu * self.per_agent(self.act_mask, mu)

    def log_std(self, like):
        return self.per_agent(-6.0 + 6.0 * torch.sigmoid(self.log_std_logits), like)

    def log_prob(self, local_obs, actions):
        mu = self.mean(local_obs)
        log_std = self.log_std(mu)
        lp = -0.5 * ((actions - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        return (lp * self.per_agent(self.act_mask, lp)).sum(-1)

    def sample(self, local_obs, k: int):
        """k samples per agent and row: (n_agents, k, ..., A)."""
        mu = self.mean(local_obs).unsqueeze(1).expand(-1, k, *([-1] * (local_obs.dim() - 1)))
        noise = self.log_std(mu).exp() * torch.randn_like(mu)
        return ((mu + noise) * self.per_agent(self.act_mask, mu)).clamp(-1.0, 1.0)  # within the data's action range


def agent_q(critics: EnsembleMLP, states, local_obs, local_act):
    """Q^i(s, o^i, a^i) for every agent: states (..., S), local_obs (n, ..., O), local_act (n, ..., A) -> (n, ...)."""
    x = torch.cat([states.expand(local_obs.shape[0], *states.shape), local_obs, local_act], -1)
    return critics(x).squeeze(-1)


@torch.no_grad()
def evaluate_decentralised(actors: AgentActors, fact: Factorisation, task: str, episodes: int, seed: int, device):
    """Episodes side by side in the MaMuJoCo env, each actor on its own local observation (deterministic mean):
    the factorisation of the single-agent observation, as in the data the actors trained on (MaMuJoCo's own local
    observations leave Walker2d's velocities unclipped). Returns the team returns and the episode lengths."""
    from gymnasium_robotics import mamujoco_v1

    envs = [mamujoco_v1.parallel_env(*MA_TASKS[task]) for _ in range(episodes)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    returns, lengths, alive = np.zeros(episodes), np.zeros(episodes, int), np.ones(episodes, bool)
    while alive.any():
        live = np.flatnonzero(alive)
        states = np.stack([envs[e].unwrapped.state() for e in live])  # the single-agent observations
        local = fact.local(torch.as_tensor(states, dtype=torch.float32, device=device), fact.obs_index, fact.max_obs)
        actions = actors.mean(local).cpu().numpy()
        for j, e in enumerate(live):
            act = {agent: actions[i, j, :len(fact.act_index[i])] for i, agent in enumerate(fact.agents)}
            _, rewards, terms, truncs, _ = envs[e].step(act)
            returns[e] += rewards[fact.agents[0]]  # the team reward, the same for every agent
            lengths[e] += 1
            alive[e] = not (any(terms.values()) or any(truncs.values()))
    for env in envs:
        env.close()
    return returns, lengths


def mix(k, q):
    """(n_agents, B, ...) per-agent values -> (G, B, ...): G = 1 with the mixer (k), every agent alone without (None)."""
    return (k * q).sum(0, keepdim=True) if k is not None else q


def build_learners(args: Args, fact: Factorisation, device) -> dict:
    """The per-agent critics, the mixer (absent with --mixer none), their targets, the actors and both optimisers,
    created in this order (the seed fixes every initial weight); the dict is also what a checkpoint holds."""
    n_agents, state_dim = len(fact.agents), fact.obs_dim
    critic_in = state_dim + fact.max_obs + fact.max_act
    critics = EnsembleMLP(n_agents, critic_in, (256, 256), 1).to(device)
    mixer = LinearMixer(state_dim, n_agents).to(device) if args.mixer == "linear" else None
    target_critics = EnsembleMLP(n_agents, critic_in, (256, 256), 1).to(device)
    target_mixer = LinearMixer(state_dim, n_agents).to(device) if mixer else None
    actors = AgentActors(n_agents, fact.max_obs, fact.max_act, fact.action_mask(device)).to(device)
    learners = {"critics": critics, "target_critics": target_critics, "actors": actors}
    learners |= {"mixer": mixer, "target_mixer": target_mixer} if mixer else {}
    copy_targets(learners)
    critic_params = list(critics.parameters()) + (list(mixer.parameters()) if mixer else [])
    learners["critic_opt"] = torch.optim.RMSprop(critic_params, lr=args.critic_lr, alpha=0.99, eps=1e-5)
    learners["actor_opt"] = torch.optim.RMSprop(actors.parameters(), lr=args.actor_lr, alpha=0.99, eps=1e-5)
    return learners


def copy_targets(learners: dict) -> None:
    learners["target_critics"].load_state_dict(learners["critics"].state_dict())
    if "mixer" in learners:
        learners["target_mixer"].load_state_dict(learners["mixer"].state_dict())


def clipped_step(opt: torch.optim.Optimizer, loss) -> None:
    """One optimiser step on `loss`, the gradient's norm clipped to 20 (the official learner's grad_norm_clip)."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(opt.param_groups[0]["params"], 20.0)
    opt.step()


def critic_step(learners: dict, batch: SegmentBatch, args: Args):
    """Regress Q_tot on the lambda-returns of the implicit-constraint-weighted target Q_tot' over each segment.
    Returns the loss, the mixing weights k (None without a mixer), Q_tot and the target's weights."""
    mixer, target_mixer = learners.get("mixer"), learners.get("target_mixer")
    states, local_obs, local_act, transition, has_row = (batch.states, batch.local_obs, batch.local_act,
                                                         batch.transition, batch.has_row)
    with torch.no_grad():
        k_target = target_mixer.k(states) if mixer else None
        q_tot_next = mix(k_target, agent_q(learners["target_critics"], states, local_obs, local_act))  # (G, B, L + 1)
        weights = masked_batch_softmax((q_tot_next / args.critic_beta).transpose(1, 2),
                                       has_row.T.unsqueeze(0)).transpose(1, 2)
        target = td_lambda_returns(batch.rewards.expand_as(q_tot_next[..., :-1]), batch.terminals, transition, has_row,
                                   weights * q_tot_next, args.gamma, args.td_lambda)
    k = mixer.k(states[:, :-1]) if mixer else None
    q_agents = agent_q(learners["critics"], states[:, :-1], local_obs[:, :, :-1], local_act[:, :, :-1])  # (n_agents, B, L)
    q_tot = mix(k, q_agents)
    td_error = (q_tot - target) * transition
    critic_loss = (td_error ** 2).sum() / (transition.sum() * td_error.shape[0])
    clipped_step(learners["critic_opt"], critic_loss)
    return critic_loss, k, q_tot.detach(), weights


def actor_step(learners: dict, batch: SegmentBatch, k, args: Args):
    """Behaviour cloning weighted by N softmax over the batch of A^i / beta_pi at each segment position, per agent,
    each agent's term scaled by its mixing weight k_i(s) (Theorem 3 with a counterfactual baseline). Returns the
    loss and the weights."""
    actors, critics, transition = learners["actors"], learners["critics"], batch.transition
    s, o, a = batch.states[:, :-1], batch.local_obs[:, :, :-1], batch.local_act[:, :, :-1]
    n_agents, M = o.shape[0], args.n_baseline_samples
    with torch.no_grad():
        sampled = actors.sample(o, M)  # (n_agents, M, B, L, A)
        q_sampled = agent_q(critics, s.expand(M, *s.shape), o.unsqueeze(1).expand(-1, M, -1, -1, -1), sampled)
        advantage = agent_q(critics, s, o, a) - q_sampled.mean(1)  # (n_agents, B, L)
        # the softmax over the batch at each segment position (the code: per timestep over its episodes)
        w = masked_batch_softmax((advantage / args.actor_beta).transpose(1, 2), transition.T.unsqueeze(0)).transpose(1, 2)
        coef = k.detach() if k is not None else torch.ones_like(advantage)
    actor_loss = -(coef * w * actors.log_prob(o, a) * transition).sum() / (transition.sum() * n_agents)
    clipped_step(learners["actor_opt"], actor_loss)
    return actor_loss, w


def decentralised_bc_step(learners: dict, batch: SegmentBatch) -> dict:
    """-mean over agents and real positions of log pi_i(a^i | o^i): each agent's BC on its own observation."""
    o, a, transition = batch.local_obs[:, :, :-1], batch.local_act[:, :, :-1], batch.transition
    actor_loss = -(learners["actors"].log_prob(o, a) * transition).sum() / (transition.sum() * o.shape[0])
    clipped_step(learners["actor_opt"], actor_loss)
    return {"actor_loss": actor_loss}


def main(args: Args) -> dict:
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.env not in MA_TASKS:
        raise SystemExit(f"error: unknown multi-agent task '{args.env}'; choose one of {', '.join(MA_TASKS)} "
                         f"(single-agent envs are algorithms/icq.py's).")
    if args.mixer not in ("linear", "none"):
        raise SystemExit(f"error: --mixer {args.mixer!r}; choose linear or none.")
    base = args.env.split("-")[0]
    set_seed(args.seed)
    device = pick_device(args.device)
    data = load_data(dataclasses.replace(args, env=base))  # the single-agent dataset of the same env
    fact = Factorisation(args.env)
    if data["observations"].shape[1] != fact.obs_dim:
        raise DataError(f"the data's states have {data['observations'].shape[1]} entries, {args.env}'s global state "
                        f"{fact.obs_dim}.")
    segments = AgentSegments(data, fact, device, args.segment_len)
    learners = build_learners(args, fact, device)
    run = Run("icq_ma", args)
    run.write_config(device, data)

    def update(step: int) -> dict:
        batch = segments.sample(args.batch_size)
        critic_loss, k, q_tot, target_weights = critic_step(learners, batch, args)
        if (step + 1) % args.target_update_every == 0:
            copy_targets(learners)
        actor_loss, weights = actor_step(learners, batch, k, args)
        q_tot_mean = (q_tot * batch.transition).sum() / (batch.transition.sum() * q_tot.shape[0])
        logged = (step + 1) % args.log_every == 0 or step + 1 == args.total_steps  # train()'s log steps
        ess = {"actor_ess": effective_sample_size(weights, batch.transition)} if logged else {}
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "q_tot": q_tot_mean,
                "target_weight_max": target_weights.max()} | ess

    def evaluator() -> dict:
        rets, lengths = evaluate_decentralised(learners["actors"], fact, args.env, args.eval_episodes,
                                               10_000 + 1000 * args.seed, device)
        return {"eval/return_mean": rets.mean(), "eval/return_std": rets.std(),
                "eval/normalized_score": float(normalized_score(base, rets.mean())), "eval/length_mean": float(lengths.mean())}

    if args.decentralised_bc:
        return train(args, run, device, {k: learners[k] for k in ("actors", "actor_opt")},
                     lambda step: decentralised_bc_step(learners, segments.sample(args.batch_size)), None, None, evaluator)
    return train(args, run, device, learners, update, None, None, evaluator)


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
