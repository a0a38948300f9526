"""Decision Transformer (DT): offline RL as return-conditioned sequence modelling.

Chen, Lu, Rajeswaran, Lee, Grover, Laskin, Abbeel, Srinivas, Mordatch 2021, "Decision Transformer:
Reinforcement Learning via Sequence Modeling", https://arxiv.org/abs/2106.01345; official code
https://github.com/kzl/decision-transformer (`gym/`).

Idea: no value function and no policy gradient. A causal transformer reads a trajectory as the token
sequence (R_1, s_1, a_1, R_2, s_2, a_2, ...), where R_t = sum_{t' >= t} r_t' is the return-to-go, and
is trained to predict each action a_t from the tokens up to s_t:
    min_theta E_{tau ~ D} sum_t || a_t - pi_theta(R_{<=t}, s_{<=t}, a_{<t}) ||^2
At test time it is conditioned on the return we ask for (a target R_1), and after each step the
target is decremented by the reward received, so the model keeps acting as a trajectory that still
has that much return to collect would.

Defaults follow the official code (gym/experiment.py, decision_transformer/models/): GPT-2 blocks
(pre-LayerNorm, ReLU MLP of width 4h, dropout 0.1) without the positional embedding, 3 layers, 1 head,
width 128; a learned timestep embedding added to each token embedding, LayerNorm on the embeddings;
the action head Linear -> tanh reads the state tokens; context K = 20; batch 64; AdamW lr 1e-4, weight
decay 1e-4, linear warm-up over 10k steps, gradient clip 0.25; 100k steps; returns-to-go undiscounted
and divided by 1000; states standardised with the dataset's statistics; trajectories drawn with
probability proportional to length, segments from a uniform start; the MSE on real positions only.
Evaluation targets: hopper 3600 / 1800, halfcheetah 12000 / 6000, walker2d 5000 / 2500 (the code's);
ant 4000 / 2000 is this project's (the top target at the best return of our ant expert data, the
second at half). The headline score is the first target's; every target's is logged.
Where this script departs from the official code:
  - segments are right-padded where the code left-pads with a mask; with causal attention and no
    positional embedding a real token never attends to a padded one, so the outputs are the same (the
    same holds at an episode's start, where the model sees the t + 1 real steps);
  - the return and state heads the code builds but never trains are left out; GPT-2's init (normal
    0.02, zero biases) on its weights, PyTorch's defaults on the DT embeddings and head, as the code;
  - `--dropout` also sets the embedding dropout (the code keeps GPT-2's 0.1 there: equal by default);
  - the code evaluates 100 episodes per target in one unseeded env; here `--eval-episodes` (10) per
    target, each in its own seeded env, the same seeds for every target;
  - gymnasium's MuJoCo v5 (the code: gym v3, D4RL data); the targets were chosen for v3.
`--delayed-reward` is the paper's delayed-reward setting (the whole return at the last step, the target not
decremented in evaluation). Data convention: trajectories end at terminals and timeouts; DT never bootstraps;
unclipped actions (the `*-unclipped` kinds) are clipped to the action space on load. Speed: segments are one (B, K)
gather from flat device tensors; attention is `F.scaled_dot_product_attention` (causal); every episode of every
target steps side by side in one batched forward. `--precision bf16`: bfloat16 autocast, fp32 master weights, the
loss in fp32.

Results: benchmark/results/dt.md.

    python algorithms/dt.py --env hopper --dataset medium-replay
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# evaluation targets (raw returns) per env, the first is the headline: the official code's, ant this project's
TARGET_RETURNS = {"hopper": (3600.0, 1800.0), "halfcheetah": (12000.0, 6000.0), "walker2d": (5000.0, 2500.0),
                  "ant": (4000.0, 2000.0)}


@dataclass
class Args:
    context_len: int = 20
    """K, the number of timesteps (3K tokens) the transformer sees"""
    embed_dim: int = 128
    """width of the token embeddings and of the transformer"""
    n_layer: int = 3
    """transformer blocks"""
    n_head: int = 1
    """attention heads"""
    dropout: float = 0.1
    """dropout on the embeddings, the attention weights and the residual branches"""
    max_ep_len: int = 1000
    """size of the timestep embedding table (later timesteps share the last entry)"""
    lr: float = 1e-4
    """AdamW learning rate after the warm-up"""
    weight_decay: float = 1e-4
    """AdamW weight decay (on every parameter, as the official code)"""
    warmup_steps: int = 10_000
    """the learning rate rises linearly from lr / warmup_steps to lr over these steps"""
    grad_clip: float = 0.25
    """clip the gradient norm to this"""
    reward_scale: float = 1000.0
    """returns-to-go are divided by this"""
    target_returns: tuple[float, ...] | None = None
    """evaluation targets (raw returns; unset: the env's, see TARGET_RETURNS); the first is the headline score"""
    delayed_reward: bool = False
    """the whole return at each trajectory's last step (the paper's delayed-reward table); targets not decremented"""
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
    total_steps: int = 100_000
    """gradient steps"""
    batch_size: int = 64
    """segments per minibatch"""
    precision: str = "fp32"
    """fp32; bf16 (autocast, fp32 master weights); or auto: bf16 where it is fast (CUDA, or a CPU listing
    amx_bf16 or avx512_bf16), else fp32"""
    eval_every: int = 10_000
    """evaluate every this many steps (0: only at the end)"""
    eval_episodes: int = 10
    """episodes per target return and evaluation (0: no evaluation at all; the official code: 100)"""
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


class CausalSelfAttention(nn.Module):
    """GPT-2 attention: softmax(q k^T / sqrt(d) + causal mask) v over all heads, then an output projection."""

    def __init__(self, dim: int, n_head: int, dropout: float):
        super().__init__()
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.n_head, self.dropout = n_head, dropout
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x):
        B, L, D = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.n_head, D // self.n_head).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=self.dropout if self.training else 0.0)
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, L, D)))


class Block(nn.Module):
    """Pre-LayerNorm GPT-2 block: x + attn(LN(x)), then x + MLP(LN(x)) with a ReLU MLP of width 4 dim."""

    def __init__(self, dim: int, n_head: int, dropout: float):
        super().__init__()
        self.ln_1, self.ln_2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = CausalSelfAttention(dim, n_head, dropout)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(), nn.Linear(4 * dim, dim), nn.Dropout(dropout))

    def forward(self, x):
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class DecisionTransformer(nn.Module):
    """(R, s, a) x T -> predicted a_t from the state token s_t; R, s, a each embedded plus a timestep embedding."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        h = args.embed_dim
        self.embed_timestep = nn.Embedding(args.max_ep_len, h)
        self.embed_return, self.embed_state, self.embed_action = nn.Linear(1, h), nn.Linear(obs_dim, h), nn.Linear(act_dim, h)
        self.embed_ln, self.embed_drop = nn.LayerNorm(h), nn.Dropout(args.dropout)
        self.blocks = nn.ModuleList(Block(h, args.n_head, args.dropout) for _ in range(args.n_layer))
        self.ln_f = nn.LayerNorm(h)
        for module in self.blocks.modules():  # GPT-2's init for the transformer blocks
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
        self.predict_action = nn.Sequential(nn.Linear(h, act_dim), nn.Tanh())

    def forward(self, rtg, states, actions, timesteps):
        """rtg (B, T), states (B, T, D), actions (B, T, A), timesteps (B, T) -> actions predicted at each s_t."""
        B, T = timesteps.shape
        time = self.embed_timestep(timesteps)
        tokens = torch.stack([self.embed_return(rtg.unsqueeze(-1)) + time, self.embed_state(states) + time,
                              self.embed_action(actions) + time], 2).reshape(B, 3 * T, -1)  # R1 s1 a1 R2 s2 a2 ...
        x = self.embed_drop(self.embed_ln(tokens))
        for block in self.blocks:
            x = block(x)
        x = self.ln_f(x).reshape(B, T, 3, -1)
        return self.predict_action(x[:, :, 1])  # read at the state tokens


def dt_loss(pred_actions, actions, mask):
    """L = mean over real positions and action dimensions of (a_hat_t - a_t)^2 (padding excluded)."""
    se = ((pred_actions.float() - actions) ** 2).mean(-1)
    return (se * mask).sum() / mask.sum()


def returns_to_go(rewards: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """R_t = sum_{t' = t}^{end of t's trajectory} r_t', undiscounted; `ends` are the last rows of the trajectories."""
    rtg = np.zeros(len(rewards), np.float64)
    start = 0
    for end in ends:
        rtg[start:end + 1] = np.cumsum(rewards[start:end + 1][::-1])[::-1]
        start = end + 1
    return rtg


def delay_rewards(rewards: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """The delayed-reward setting: each trajectory's whole return at its last step, zero elsewhere."""
    delayed = np.zeros_like(rewards)
    starts = np.r_[0, ends[:-1] + 1]
    delayed[ends] = np.add.reduceat(rewards.astype(np.float64), starts)
    return delayed


class Segments:
    """The dataset as flat tensors on the device with each row's trajectory bounds; a batch of K-step
    segments is one gather. Trajectories are chosen with probability proportional to length, the start
    uniformly within the trajectory; positions past its end are padding (mask 0, right-padded)."""

    def __init__(self, data: dict, args: Args, device: torch.device, eps: float = 1e-6):
        ends = np.flatnonzero(data["terminals"] | data["timeouts"])
        if len(ends) == 0:
            raise DataError("the data has no terminal or timeout flag, so no trajectory ends; DT needs trajectories.")
        n = ends[-1] + 1  # rows after the last end belong to no complete trajectory (the code drops them too)
        starts = np.r_[0, ends[:-1] + 1]
        lengths = ends - starts + 1
        if args.context_len > lengths.max():
            raise DataError(f"--context-len {args.context_len} is longer than every trajectory (the longest has "
                            f"{lengths.max()} steps); choose at most {lengths.max()}.")
        rewards = data["rewards"][:n]
        rewards = delay_rewards(rewards, ends) if args.delayed_reward else rewards
        obs = data["observations"][:n]
        mean = obs.mean(0) if args.normalize_states else np.zeros(obs.shape[1])
        std = obs.std(0) + eps if args.normalize_states else np.ones(obs.shape[1])
        device_tensor = lambda x, dtype=torch.float32: torch.as_tensor(np.asarray(x), dtype=dtype, device=device)
        self.obs_mean, self.obs_std = device_tensor(mean), device_tensor(std)
        self.obs = (device_tensor(obs) - self.obs_mean) / self.obs_std
        self.actions = device_tensor(data["actions"][:n])
        self.rtg = device_tensor(returns_to_go(rewards, ends) / args.reward_scale)
        step_in_traj = np.arange(n) - np.repeat(starts, lengths)
        self.timesteps = device_tensor(np.minimum(step_in_traj, args.max_ep_len - 1), torch.long)
        self.traj_start, self.traj_len = device_tensor(starts, torch.long), device_tensor(lengths, torch.long)
        self.traj_end = device_tensor(np.repeat(ends + 1, lengths), torch.long)  # each row's trajectory end (exclusive)
        self.p_traj = device_tensor(lengths / lengths.sum())
        self.K, self.device, self.n_traj = args.context_len, device, len(lengths)
        self.returns = np.add.reduceat(rewards.astype(np.float64), starts)

    def sample(self, batch_size: int):
        """rtg (B, K), states (B, K, D), actions (B, K, A), timesteps (B, K), mask (B, K)."""
        traj = torch.multinomial(self.p_traj, batch_size, replacement=True)
        first = self.traj_start[traj] + (torch.rand(batch_size, device=self.device) * self.traj_len[traj]).long()
        idx = first.unsqueeze(1) + torch.arange(self.K, device=self.device)
        end = self.traj_end[first].unsqueeze(1)
        mask = (idx < end).float()  # built before padding: positions past the trajectory's end are padding
        idx = torch.minimum(idx, end - 1)  # padded positions repeat the last row; the mask removes them
        return self.rtg[idx], self.obs[idx], self.actions[idx], self.timesteps[idx], mask


@torch.no_grad()
def evaluate_targets(model: DecisionTransformer, env_name: str, targets, episodes: int, seed: int,
                     segments: Segments, args: Args, device: torch.device):
    """Every episode of every target side by side: one batched forward per env step over the live episodes,
    each conditioned on its last K steps. Returns {target: episode returns}, {target: episode lengths} and
    episodes per second."""
    import time

    t0 = time.perf_counter()
    model.eval()
    M = episodes * len(targets)
    envs = [make_env(env_name) for _ in range(M)]
    horizon = envs[0].spec.max_episode_steps or args.max_ep_len
    obs_dim, act_dim = segments.obs.shape[1], segments.actions.shape[1]
    states = torch.zeros(M, horizon, obs_dim, device=device)
    actions = torch.zeros(M, horizon, act_dim, device=device)
    rtg = torch.zeros(M, horizon, device=device)
    rtg[:, 0] = torch.tensor(np.repeat(targets, episodes), dtype=torch.float32, device=device) / args.reward_scale
    timesteps = torch.arange(horizon, device=device).clamp(max=args.max_ep_len - 1).expand(M, -1)
    obs = np.stack([e.reset(seed=seed + i % episodes)[0] for i, e in enumerate(envs)])
    returns, lengths, alive = np.zeros(M), np.zeros(M, int), np.ones(M, bool)
    autocast = autocast_for(args.precision, device)
    for t in range(horizon):
        live = np.flatnonzero(alive)
        rows = torch.as_tensor(live, device=device)
        states[rows, t] = (torch.as_tensor(obs[live], dtype=torch.float32, device=device) - segments.obs_mean) / segments.obs_std
        window = slice(max(0, t + 1 - args.context_len), t + 1)  # every live episode has the same history length
        with autocast():  # a_t's own token is not yet known; it is zero and, coming after s_t, never attended to
            pred = model(rtg[rows, window], states[rows, window], actions[rows, window], timesteps[rows, window])
        act = pred[:, -1].float()
        actions[rows, t] = act
        act = act.cpu().numpy()
        rewards = np.zeros(len(live))
        for j, i in enumerate(live):
            obs[i], rewards[j], term, trunc, _ = envs[i].step(act[j])
            alive[i] = not (term or trunc)
        returns[live] += rewards
        lengths[live] += 1
        if t + 1 < horizon:  # R_{t+1} = R_t - r_t / scale (the delayed setting keeps the target)
            decrement = 0.0 if args.delayed_reward else torch.as_tensor(rewards, dtype=torch.float32, device=device)
            rtg[rows, t + 1] = rtg[rows, t] - decrement / args.reward_scale
        if not alive.any():
            break
    for e in envs:
        e.close()
    model.train()
    per_target = lambda v: {g: v[k * episodes:(k + 1) * episodes] for k, g in enumerate(targets)}
    return per_target(returns), per_target(lengths), M / (time.perf_counter() - t0)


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


def main(args: Args) -> dict:
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    set_seed(args.seed)
    device = pick_device(args.device)
    args.precision = pick_precision(args.precision, device)
    autocast = autocast_for(args.precision, device)
    data = load_data(args)
    targets = tuple(args.target_returns or TARGET_RETURNS[args.env])
    if any(g <= 0 for g in targets):
        raise SystemExit(f"error: --target-returns {targets}: a target is the return the policy is asked to reach "
                         f"from the start, so it must be positive (the env's defaults: {TARGET_RETURNS[args.env]}).")
    args.target_returns = targets  # config.json records the targets used
    segments = Segments(data, args, device)
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]

    model = DecisionTransformer(obs_dim, act_dim, args).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min((s + 1) / args.warmup_steps, 1.0))
    run = Run("dt", args)
    run.write_config(device, data)

    def update(step: int) -> dict:
        rtg, states, actions, timesteps, mask = segments.sample(args.batch_size)
        with autocast():
            pred = model(rtg, states, actions, timesteps)
        loss = dt_loss(pred, actions, mask)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        optimizer.step()
        scheduler.step()
        return {"action_loss": loss}

    def evaluator() -> dict:
        by_target, lengths, episodes_per_s = evaluate_targets(model, args.env, targets, args.eval_episodes,
                                                              10_000 + 1000 * args.seed, segments, args, device)
        metrics = {"speed/eval_episodes_per_s": episodes_per_s}
        for g, rets in by_target.items():
            metrics |= {f"eval/return_mean@{g:g}": rets.mean(), f"eval/return_std@{g:g}": rets.std(),
                        f"eval/normalized_score@{g:g}": float(normalized_score(args.env, rets.mean())),
                        f"eval/length_mean@{g:g}": float(lengths[g].mean())}
        first = f"{targets[0]:g}"
        return metrics | {key: metrics[f"{key}@{first}"] for key in
                          ("eval/return_mean", "eval/return_std", "eval/normalized_score", "eval/length_mean")}

    modules = {"model": model, "optimizer": optimizer, "scheduler": scheduler}
    return train(args, run, device, modules, update, None, None, evaluator)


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
