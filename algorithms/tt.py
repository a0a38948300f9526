"""Trajectory Transformer (TT): offline RL as modelling discretised trajectories, acting by beam-search planning.

Janner, Li, Levine 2021, "Offline Reinforcement Learning as One Big Sequence Modeling Problem", NeurIPS 2021,
https://arxiv.org/abs/2106.02039; official code https://github.com/jannerm/trajectory-transformer.

Idea: discretise every dimension of every transition (s_t, a_t, r_t, V_t) into N bins, so that a trajectory is one
long token sequence, and train a GPT to predict each token from all earlier ones:
    max_theta  sum_t sum_i  log P_theta(tau_t^i | tau_t^{<i}, tau_{<t}),
with V_t = sum_{k>=1} gamma^{k-1} r_{t+k} the discounted reward-to-go after step t. Acting is planning: at every env
step a beam search grows trajectories from the current state with the model as dynamics and policy at once (actions
sampled from it, next states its most likely ones), scores each by sum_{i<=t} gamma^i r_i + gamma^{t+1} V_t with r
and V the model's expected values, and executes the best plan's first action.
Defaults follow the official code's config/offline.py, which its README calls current (the paper's table says beam
256, horizon 10, k_act 20): N = 100 quantile bins; windows of 10 transitions; the reward at a true terminal -100; a
GPT of 4 pre-LayerNorm GELU blocks, 4 heads, width 128, dropout 0.1, a learned positional embedding, one embedding
table with an offset per dimension, one bias-free output matrix per transition dimension (the code's EinLinear),
value tokens masked from attention; batch 256; AdamW (0.9, 0.95), weight decay 0.1 on linear weights only; lr 6e-4,
warm-up over one epoch of tokens, then the code's unclamped cosine floored at 10% (TokenLrSchedule); clip 1.0; loss
weights action 5, reward 1, value 1, observation 1; int(1e6 / windows * 50) epochs. Planning: horizon 15, beam 128,
n_expand 2, greedy observations (k_obs 1), actions sampled after a cdf filter at 0.6, reward and value decoded as
their expected bin centre, replanning every step on the last 5 real transitions. The per-dataset overrides of
config/offline.py are OFFICIAL_OVERRIDES below, chosen by the data's kind (a D4RL file's name carries it).
Departures from the official code:
  - quantile edges at the sorted ranks floor(i n / N) (the code: every ceil(n / N)-th sorted value, the same when N
    divides n, fewer than N bins when ceil(n / N) (N - 1) >= n); windows drawn uniformly with replacement, full
    batches (the code: shuffled epochs, a short last batch);
  - this project's loader keeps every row of a file with `next_observations` (the code's D4RL reader drops the
    data's last row); without them it drops each timeout step, so a timed-out trajectory is one row shorter;
  - query, key and value are one Linear of width 3h (the code: three, the same init and function);
  - rewards and values are decoded only as expectations (the code's default; its percentile option is left out),
    the plan is renewed every step (its default plan_freq 1, the only mode here), and greedy tokens are the argmax
    (the code samples among exactly tied logits);
  - the live episodes are planned side by side with a key-value cache (KVCache); `--no-kv-cache` runs the code's
    full window for every token, the reference;
  - `--eval-episodes` seeded episodes (10), only at the end by default (the code: one per run, 15 runs);
  - ant keeps its first 27 observation dimensions (as the code); the envs are gymnasium's MuJoCo v5 (the code: D4RL
    v2 on mujoco-py). `--precision bf16` trains and plans under bfloat16 autocast with fp32 master weights.
Data convention: trajectories split on terminals and timeouts (rows after the last one close a trajectory); V_t
sums rewards to the trajectory's end (no bootstrap at a timeout, as the code); positions past a trajectory's end are
the stop token (in every dimension) and are trained on; positions at or past the env's episode limit (1000) are out
of the loss, as in the code. Unclipped actions (the `*-unclipped` kinds) are clipped to the action space on load.
Results: benchmark/results/tt.md; benchmark/tt_planning.py times the planner with and without the cache.

    python algorithms/tt.py --env hopper --dataset medium-replay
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

# config/offline.py of the official code: the base settings, then the per-dataset overrides (k_act 0 and cdf_act 0:
# that filter off). An option given on the command line wins over both.
OFFICIAL_BASE = {"batch_size": 256, "n_epochs_ref": 50, "horizon": 15, "beam_width": 128, "k_act": 0, "cdf_act": 0.6}
OFFICIAL_OVERRIDES = {
    "halfcheetah-medium": {"horizon": 5, "beam_width": 32},
    "halfcheetah-medium-replay": {"horizon": 5, "beam_width": 32},
    "halfcheetah-medium-expert": {"beam_width": 32},
    "hopper-medium-replay": {"n_epochs_ref": 80},
    "walker2d-medium-expert": {"horizon": 5},
    "walker2d-medium-replay": {"n_epochs_ref": 80, "horizon": 20, "beam_width": 32, "k_act": 40, "cdf_act": 0.0},
    "ant-medium": {"batch_size": 128, "horizon": 5},
    "ant-medium-replay": {"batch_size": 128, "horizon": 5},
    "ant-random": {"batch_size": 128, "horizon": 5},
}
OBS_KEPT = {"ant": 27}  # the code drops ant's contact forces: the first 27 dims are position and velocity
VALUE_PLACEHOLDER = 1e6  # a real transition's value token in the planning context (never attended to)


@dataclass
class Args:
    # integer options whose help gives 0 a meaning (every other size or count must be >= 1)
    may_be_zero: ClassVar[tuple[str, ...]] = ("k_obs", "k_act")
    n_bins: int = 100
    """N, bins per dimension (token N is the stop token)"""
    discretizer: str = "quantile"
    """quantile (bins of equal counts, the official) or uniform (equal widths)"""
    seq_len: int = 10
    """transitions per training window; the model's block size is seq_len * D - 1 tokens"""
    discount: float = 0.99
    """gamma of the value tokens and of the plan score"""
    termination_penalty: float | None = -100.0
    """the reward at a true terminal is replaced by this (unset: the data's reward)"""
    n_layer: int = 4
    """transformer blocks"""
    n_head: int = 4
    """attention heads"""
    embed_dim: int = 128
    """width of the transformer (the official n_embd 32 per head times 4 heads)"""
    dropout: float = 0.1
    """dropout on the embeddings, the attention weights and the residual branches"""
    lr: float = 6e-4
    """AdamW learning rate at the end of the warm-up"""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas"""
    weight_decay: float = 0.1
    """AdamW weight decay on the weights of linear layers (and the output heads); none on biases, norms, embeddings"""
    lr_decay: bool = True
    """linear warm-up over one epoch of tokens, then the code's cosine floored at 10% (else a constant lr)"""
    grad_clip: float = 1.0
    """clip the gradient norm to this"""
    action_weight: float = 5.0
    """loss weight of the action tokens"""
    reward_weight: float = 1.0
    """loss weight of the reward tokens"""
    value_weight: float = 1.0
    """loss weight of the value tokens (the observation tokens' weight is 1)"""
    n_epochs_ref: int | None = None
    """when --total-steps is unset: train int(1e6 / windows * n_epochs_ref) epochs (unset: the official table)"""
    horizon: int | None = None
    """planning horizon in transitions (unset: the official table, 15 by default)"""
    beam_width: int | None = None
    """beams kept after each planning step (unset: the official table, 128 by default)"""
    n_expand: int = 2
    """each beam is copied this many times before its actions are sampled"""
    k_obs: int = 1
    """observation tokens from the top k only (1: the most likely, greedy; 0: no top-k filter)"""
    k_act: int | None = None
    """action tokens from the top k only (0: no top-k filter; unset: the official table, off by default)"""
    cdf_obs: float = 0.0
    """drop the least likely observation tokens holding this much probability mass (0: no cdf filter)"""
    cdf_act: float | None = None
    """drop the least likely action tokens holding this much mass (0: none; unset: the official table, 0.6)"""
    max_context_transitions: int = 5
    """real transitions kept as the planning prefix; the model window is this many times D, minus 1, tokens"""
    kv_cache: bool = True
    """plan with the per-layer key-value cache (--no-kv-cache: the full window for every token, the reference)"""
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
    total_steps: int | None = None
    """gradient steps (unset: the official budget, see --n-epochs-ref)"""
    batch_size: int | None = None
    """windows per minibatch (unset: the official table, 256; ant 128)"""
    precision: str = "fp32"
    """fp32; bf16 (autocast, fp32 master weights); or auto: bf16 where it is fast (CUDA, or a CPU listing
    amx_bf16 or avx512_bf16), else fp32"""
    eval_every: int = 0
    """evaluate every this many steps (0: only at the end; planning is slow)"""
    eval_episodes: int = 10
    """episodes per evaluation, planned side by side (0: no evaluation at all; the official code: 1 per run)"""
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


# ---------------------------------------------------------------- the discretiser

class Discretizer:
    """Per-dimension bin edges (D, N + 1): token i of dimension d stands for [edges[d, i], edges[d, i + 1]) (the last
    bin closed), reconstructed as the bin's centre; values outside the data's range go to the first or last bin."""

    def __init__(self, data: np.ndarray, n_bins: int, kind: str, device: torch.device):
        if kind == "quantile":  # equal counts: edge i at the sorted rank floor(i n / N), the last edge the maximum
            ranks = np.arange(n_bins) * len(data) // n_bins
            edges = np.concatenate([np.sort(data, 0)[ranks], data.max(0, keepdims=True)])
        elif kind == "uniform":
            edges = np.linspace(data.min(0), data.max(0), n_bins + 1)
        else:
            raise SystemExit(f"error: unknown --discretizer '{kind}'; choose quantile or uniform.")
        self.edges = torch.as_tensor(edges.T, dtype=torch.float32, device=device).contiguous()
        self.centres = (self.edges[:, :-1] + self.edges[:, 1:]) / 2
        self.n_bins = n_bins

    def tokens(self, x: torch.Tensor, dims: slice = slice(None)) -> torch.Tensor:
        """x (..., d) of the dimensions `dims` -> bin indices (..., d): the last edge at or below each value."""
        flat = x.reshape(-1, x.shape[-1]).float().T.contiguous()
        idx = torch.searchsorted(self.edges[dims], flat, right=True) - 1
        return idx.clamp(0, self.n_bins - 1).T.reshape(x.shape)

    def values(self, tokens: torch.Tensor, dims: slice = slice(None)) -> torch.Tensor:
        """Bin indices (..., d) -> the bins' centres; the stop token reads as the last bin, as the code's."""
        flat = tokens.reshape(-1, tokens.shape[-1]).clamp(max=self.n_bins - 1).T
        return self.centres[dims].gather(1, flat).T.reshape(tokens.shape)

    def expectation(self, probs: torch.Tensor, dim: int) -> torch.Tensor:
        """E[x] = sum_{i<N} p_i c_i for probs (R, N + 1) over the tokens of dimension `dim` (the stop token's mass
        dropped, not renormalised, as the code's value_expectation)."""
        return probs[:, :self.n_bins] @ self.centres[dim]


# ---------------------------------------------------------------- the data: token windows

def discounted_values(rewards: np.ndarray, starts: np.ndarray, lengths: np.ndarray, discount: float) -> np.ndarray:
    """V_t = sum_{k>=1} gamma^{k-1} r_{t+k} within t's trajectory (0 at its last step; the code's values)."""
    traj = np.repeat(np.arange(len(starts)), lengths)  # each row's trajectory and its step in it
    step = np.arange(len(rewards)) - np.repeat(starts, lengths)
    padded_rewards = np.zeros((len(starts), lengths.max() + 1))  # (trajectory, step), zero past the end
    padded_rewards[traj, step] = rewards
    padded_values = np.zeros_like(padded_rewards)
    for p in range(lengths.max() - 2, -1, -1):  # V_p = r_{p+1} + gamma V_{p+1}
        padded_values[:, p] = padded_rewards[:, p + 1] + discount * padded_values[:, p + 1]
    return padded_values[traj, step]


class TokenWindows:
    """The dataset as one (rows, D) token table on the device, a row per transition laid out as
    (s^1..s^obs_dim, a^1..a^act_dim, r, V). A batch is B windows of seq_len transitions from every start but a
    trajectory's last step, flattened to seq_len * D tokens: inputs the first seq_len * D - 1, targets the last."""

    def __init__(self, data: dict, args: Args, obs_dim: int, max_path_length: int, device: torch.device):
        n = len(data["rewards"])
        ends = np.flatnonzero(data["terminals"] | data["timeouts"])
        if len(ends) == 0 or ends[-1] != n - 1:
            ends = np.r_[ends, n - 1]  # the data's end closes its last trajectory
        starts = np.r_[0, ends[:-1] + 1]
        lengths = ends - starts + 1
        rewards = data["rewards"].astype(np.float64)
        if args.termination_penalty is not None:
            rewards[data["terminals"]] = args.termination_penalty
        values = discounted_values(rewards, starts, lengths, args.discount)
        joined = np.concatenate([data["observations"][:, :obs_dim], data["actions"], rewards[:, None],
                                 values[:, None]], 1).astype(np.float32)
        self.discretizer = Discretizer(joined, args.n_bins, args.discretizer, device)
        self.tokens = self.discretizer.tokens(torch.as_tensor(joined, device=device))
        def to_long(x):
            return torch.as_tensor(x, dtype=torch.long, device=device)

        self.row_traj_start = to_long(np.repeat(starts, lengths))
        self.row_traj_end = to_long(np.repeat(ends + 1, lengths))
        first = np.setdiff1d(np.arange(n), ends)  # every row but a trajectory's last starts a window (the code's)
        if len(first) == 0:
            raise DataError("every trajectory in the data has a single step; TT needs windows of at least two.")
        self.first = to_long(first)
        real = np.minimum(args.seq_len, ends[np.searchsorted(ends, first)] + 1 - first)
        self.target_tokens = torch.as_tensor(real * joined.shape[1] - 1)  # CPU: non-stop targets, for the schedule
        self.seq_len, self.dim, self.stop = args.seq_len, joined.shape[1], args.n_bins
        self.max_path_length, self.n_rows, self.device = max_path_length, n, device
        self.queue, self.queue_tokens = None, []

    def __len__(self) -> int:
        return len(self.first)

    def sample(self, batch_size: int):
        """inputs (B, T), targets (B, T), loss mask (B, T) with T = seq_len * D - 1, and the number of targets that
        are not the stop token. The windows of the next 1000 batches are drawn at once on the CPU, where their
        token counts are summed: one host-to-device copy per 1000 steps, no sync in between."""
        if not self.queue_tokens or len(self.queue[-1]) != batch_size:
            picks = torch.randint(len(self.first), (1000, batch_size))
            self.queue_tokens = self.target_tokens[picks].sum(1).tolist()[::-1]
            self.queue = list(self.first[picks.to(self.device)].unbind(0))[::-1]
        first, n_tokens = self.queue.pop(), self.queue_tokens.pop()
        rows = first[:, None] + torch.arange(self.seq_len, device=self.device)
        past_end = rows >= self.row_traj_end[first][:, None]
        tokens = self.tokens[rows.clamp(max=self.n_rows - 1)].masked_fill(past_end[..., None], self.stop)
        in_path = (rows - self.row_traj_start[first][:, None]) < self.max_path_length
        flat, mask = tokens.flatten(1), in_path.repeat_interleave(self.dim, 1).float()
        return flat[:, :-1], flat[:, 1:], mask[:, :-1], n_tokens  # the code's mask is the input position's


# ---------------------------------------------------------------- the model

class ValueMaskedSelfAttention(nn.Module):
    """Multi-head attention softmax(q k^T / sqrt(d) + mask) v: causal, and no query attends to a value token. With a
    KVCache the new tokens' keys and values are appended to the cached ones and attend over them."""

    def __init__(self, dim: int, n_head: int, dropout: float):
        super().__init__()
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.n_head, self.dropout = n_head, dropout
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x, allowed, cache=None, layer: int = 0):
        B, T, E = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_head, E // self.n_head).permute(2, 0, 3, 1, 4)
        if cache is not None:
            k, v = cache.write(layer, k, v)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, dropout_p=self.dropout if self.training else 0.0)
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, T, E)))


class GeluBlock(nn.Module):
    """Pre-LayerNorm GPT block: x + attn(LN(x)), then x + MLP(LN(x)) with a GELU MLP of width 4 dim."""

    def __init__(self, dim: int, n_head: int, dropout: float):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = ValueMaskedSelfAttention(dim, n_head, dropout)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim), nn.Dropout(dropout))

    def forward(self, x, allowed, cache=None, layer: int = 0):
        x = x + self.attn(self.ln1(x), allowed, cache, layer)
        return x + self.mlp(self.ln2(x))


class TrajectoryGPT(nn.Module):
    """Tokens of a window that starts at a transition's first token -> logits (N + 1 per token) of the next token.
    Token j of the window is dimension j mod D; its embedding is row (j mod D) N + token of one table (the stop
    token one shared row), plus the position's; the output at j goes through head j mod D (the code's EinLinear)."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        D, N, E = obs_dim + act_dim + 2, args.n_bins, args.embed_dim
        self.obs_dim, self.act_dim, self.transition_dim, self.n_bins = obs_dim, act_dim, D, N
        self.block_size = args.seq_len * D - 1
        self.tok_emb = nn.Embedding(N * D + 1, E)
        self.pos_emb = nn.Parameter(torch.zeros(self.block_size, E))
        self.drop = nn.Dropout(args.dropout)
        self.blocks = nn.ModuleList(GeluBlock(E, args.n_head, args.dropout) for _ in range(args.n_layer))
        self.ln_f = nn.LayerNorm(E)
        self.head = nn.Parameter(torch.empty(D, N + 1, E))  # one bias-free (N + 1) x E output matrix per dimension
        for module in self.modules():  # the code's init: normal 0.02 for linear and embedding weights, zero biases
            if isinstance(module, (nn.Linear, nn.Embedding)):
                nn.init.normal_(module.weight, std=0.02)
            if isinstance(module, nn.Linear):
                nn.init.zeros_(module.bias)
        nn.init.uniform_(self.head, -1 / math.sqrt(E), 1 / math.sqrt(E))  # EinLinear keeps PyTorch's Linear init
        position = torch.arange(self.block_size)
        is_value = position % D == D - 1
        allowed = (position[None, :] <= position[:, None]) & ~is_value[None, :]  # (query, key): causal, no value key
        self.register_buffer("allowed", allowed, persistent=False)

    def forward(self, tokens, cache=None, last_only: bool = False):
        """tokens (B, T): bin indices, N the stop token; with a cache they continue its window at cache.length.
        Returns logits (B, T, N + 1), or (B, 1, N + 1) of the last token with last_only."""
        B, T = tokens.shape
        start = cache.length if cache is not None else 0
        if start + T > self.block_size:
            raise ValueError(f"{start + T} tokens exceed the model's block size {self.block_size}")
        position = torch.arange(start, start + T, device=tokens.device)
        dim = position % self.transition_dim
        ids = torch.where(tokens == self.n_bins, self.n_bins * self.transition_dim, tokens + dim * self.n_bins)
        x = self.drop(self.tok_emb(ids) + self.pos_emb[start:start + T])
        allowed = self.allowed[start:start + T, :start + T]
        for layer, block in enumerate(self.blocks):
            x = block(x, allowed, cache, layer)
        if cache is not None:
            cache.length += T
        if last_only:
            x, dim = x[:, -1:], dim[-1:]
        return torch.einsum("bte,tve->btv", self.ln_f(x), self.head[dim])


class KVCache:
    """Each layer's keys and values (rows, heads, capacity, head_dim) of every row's window. `start`: where the
    window begins in the full token sequence; `length`: how many of its tokens are cached.

    Why: the planner shows the model at most max_context_transitions * D - 1 tokens, cropped by whole transitions
    from the front so that the window starts at a transition's first token (the code's `max_block` crop), and the
    code runs that whole window for every sampled token. With the cache a new token costs one token's forward; when
    beams are copied (n_expand) and selected (top-k), the cache rows are repeated and reordered with them (select).
    Positions are absolute within the window (a learned embedding), so when the crop moves the window's start (once
    per transition once the window is full, at the first observation token) the cache is recomputed for the
    cropped window, each distinct prefix once (refill_cache). That is the same computation as the full forward up
    to float rounding (other batch shapes): on a CPU in fp32 both planners pick the same actions from the same seed
    (a test); on a GPU or in bf16 a near-tie can send them apart."""

    def __init__(self, n_layer: int, capacity: int):
        self.n_layer, self.capacity = n_layer, capacity
        self.reset(None)

    def reset(self, start) -> None:
        self.start, self.length, self.rows = start, 0, None
        self.keys, self.values = [None] * self.n_layer, [None] * self.n_layer

    def select(self, rows) -> None:
        """Keep, repeat or reorder the rows as the beams are: row i becomes the old row rows[i]. The gather waits
        for the next write, so a selection that a recompute then discards costs nothing."""
        self.rows = rows if self.rows is None else self.rows[rows]

    def write(self, layer: int, k, v):
        """Append the new tokens' k, v (rows, heads, T, head_dim); returns all of the window's so far."""
        if self.rows is not None and layer == 0:
            self.keys = [c if c is None else c[self.rows] for c in self.keys]
            self.values = [c if c is None else c[self.rows] for c in self.values]
            self.rows = None
        end = self.length + k.shape[2]
        if self.keys[layer] is None:
            shape = (k.shape[0], k.shape[1], self.capacity, k.shape[3])
            self.keys[layer], self.values[layer] = k.new_empty(shape), v.new_empty(shape)
        self.keys[layer][:, :, self.length:end] = k
        self.values[layer][:, :, self.length:end] = v
        return self.keys[layer][:, :, :end], self.values[layer][:, :, :end]


# ---------------------------------------------------------------- training

def tt_loss(logits, targets, mask, weights):
    """The weighted next-token cross-entropy, averaged over all B x T targets (masked ones in the count, as the
    code): L = 1 / (B T) sum_{b,j} w_{dim(j+1)} m_{b,j} (-log P_theta(y_{b,j} | x_{b,<=j})). Returns L and the
    per-token cross-entropy (B, T)."""
    ce = F.cross_entropy(logits.float().transpose(1, 2), targets, reduction="none")
    return (ce * weights * mask).mean(), ce.detach()


class TokenLrSchedule:
    """The code's schedule, counted in targets that are not the stop token: lr_mult rises linearly to 1 over
    `warmup` tokens, then is max(0.1, (1 + cos(pi p)) / 2) with p = (tokens - warmup) / (final - warmup): at the
    floor for p in [0.8, 1.2], back to 1 at p = 2 (p is not clamped, as in the code, which trains to p ~ 2 and
    beyond). main sets warmup to one epoch of windows times the block size (so a little more than one epoch of
    non-stop targets) and final to 20 of those. Set after each step, so the first step runs at the full lr, as the
    code's."""

    def __init__(self, optimizer, lr: float, warmup: int, final: int, decay: bool):
        self.optimizer, self.lr, self.decay = optimizer, lr, decay
        self.warmup, self.final, self.tokens = warmup, final, 0

    def step(self, n_tokens: int) -> float:
        self.tokens += n_tokens
        if not self.decay:
            return self.lr
        if self.tokens < self.warmup:
            mult = self.tokens / max(1, self.warmup)
        else:
            progress = (self.tokens - self.warmup) / max(1, self.final - self.warmup)
            mult = max(0.1, 0.5 * (1.0 + math.cos(math.pi * progress)))
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr * mult
        return self.lr * mult

    def state_dict(self) -> dict:
        return {"tokens": self.tokens}

    def load_state_dict(self, state: dict) -> None:
        self.tokens = state["tokens"]


def decay_groups(model: TrajectoryGPT, weight_decay: float) -> list:
    """Weight decay on the linear layers' and output heads' weights; none on biases, norms, embeddings, positions."""
    decay = [m.weight for m in model.modules() if isinstance(m, nn.Linear)] + [model.head]
    ids = {id(p) for p in decay}
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": [p for p in model.parameters() if id(p) not in ids], "weight_decay": 0.0}]


# ---------------------------------------------------------------- beam search

def cdf_filter(logits, cdf: float):
    """Drop the unlikely tail: sorted ascending, the longest run of least likely tokens whose mass stays below `cdf`
    (and every token as unlikely as its last) gets logit -1000; the kept, most likely tokens hold more than 1 - cdf
    of the mass and are the fewest that do (the code's filter_cdf)."""
    probs = logits.softmax(-1)
    ascending = probs.sort(-1).values
    tail = (ascending.cumsum(-1) < cdf).sum(-1, keepdim=True)
    threshold = ascending.gather(-1, (tail - 1).clamp(min=0))
    return logits.masked_fill(probs <= threshold, -1000.0)


def top_k_filter(logits, k: int):
    """Keep the k largest logits (and ties with the k-th), the rest -inf."""
    kth = logits.topk(min(k, logits.shape[-1]), -1).values[:, -1:]
    return logits.masked_fill(logits < kth, float("-inf"))


def next_token_logits(model: TrajectoryGPT, tokens, budget: int, cache: KVCache | None = None):
    """Logits (R, N + 1) of the token after each row of `tokens` (R, L). The model sees the last <= budget tokens,
    cropped by whole transitions so the window starts at a transition's first token (the code's crop). Without a
    cache the window runs in full (the code); with one, only the tokens not yet cached do, unless the crop moved the
    window's start: then the cache is recomputed from the cropped window."""
    L, D = tokens.shape[1], model.transition_dim
    start = 0 if L <= budget else D * math.ceil((L - budget) / D)
    if cache is None:
        return model(tokens[:, start:], last_only=True)[:, -1]
    if cache.start != start:
        return refill_cache(model, tokens[:, start:], cache, start)
    return model(tokens[:, start + cache.length:], cache, last_only=True)[:, -1]


def refill_cache(model: TrajectoryGPT, window, cache: KVCache, start: int):
    """Recompute the cache for a new window (R, L) one transition at a time, each distinct prefix once: beams that
    share their oldest transitions (most do, and all share the real context) share those positions' keys and
    values, since a position sees only what precedes it. Returns the last token's logits (R, N + 1)."""
    cache.reset(start)
    R, L = window.shape
    prefix_of = torch.zeros(R, dtype=torch.long, device=window.device)  # each row's distinct prefix so far
    done = 0
    for end in [*range(model.transition_dim, L, model.transition_dim), L]:
        distinct, inverse = torch.unique(window[:, :end], dim=0, return_inverse=True)
        a_row = inverse.new_empty(len(distinct)).scatter_(0, inverse, torch.arange(R, device=window.device))
        cache.select(prefix_of[a_row])  # each distinct prefix continues its shorter prefix's keys and values
        logits = model(distinct[:, done:end], cache, last_only=True)[:, -1]
        prefix_of, done = inverse, end
    cache.select(prefix_of)
    return logits[prefix_of]


def sample_tokens(model, tokens, n: int, budget: int, cache, top_k: int = 0, cdf: float = 0.0):
    """Append n tokens to every row, each drawn from the model after the cdf and top-k filters (top_k 1: the most
    likely). Returns the longer rows and each new token's unfiltered probabilities (R, n, N + 1)."""
    probs = []
    for _ in range(n):
        logits = next_token_logits(model, tokens, budget, cache).float()
        probs.append(logits.softmax(-1))
        if cdf:
            logits = cdf_filter(logits, cdf)
        if top_k:
            logits = top_k_filter(logits, top_k)
        new = logits.argmax(-1, keepdim=True) if top_k == 1 else torch.multinomial(logits.softmax(-1), 1)
        tokens = torch.cat([tokens, new], 1)
    return tokens, torch.stack(probs, 1)


@torch.no_grad()
def beam_plan(model: TrajectoryGPT, discretizer: Discretizer, prefix, args: Args, budget: int,
              use_cache: bool = True):
    """Beam search from each episode's prefix (M, L: its context transitions and current observation tokens), all
    beams of all episodes as the rows of one batch (episode m's beams are rows m W .. m W + W - 1). Per step t:
    copy each beam n_expand times, sample its actions, decode r_t and V_t as expectations, score every candidate by
    sum_{i<=t} gamma^i r_i + gamma^{t+1} V_t, keep each episode's best W, then add the greedy next observation.
    Returns each episode's best plan (M, horizon, D) of tokens."""
    M, W, E, H = len(prefix), args.beam_width, args.n_expand, args.horizon
    obs_dim, act_dim, D = model.obs_dim, model.act_dim, model.transition_dim
    device = prefix.device
    cache = KVCache(len(model.blocks), budget) if use_cache else None
    tokens = prefix.repeat_interleave(W, 0)
    rewards = torch.zeros(M * W, H + 1, device=device)  # r_0 .. r_t, then V_t in column t + 1
    discounts = args.discount ** torch.arange(H + 1, device=device, dtype=torch.float32)
    expand = torch.arange(M * W, device=device).view(M, W).repeat(1, E).flatten()  # each episode's beams, E times
    offsets = torch.arange(M, device=device)[:, None] * (E * W)
    for t in range(H):
        tokens, rewards = tokens[expand], rewards[expand]
        if cache is not None:
            cache.select(expand)
        tokens, _ = sample_tokens(model, tokens, act_dim, budget, cache, args.k_act, args.cdf_act)
        tokens, probs = sample_tokens(model, tokens, 2, budget, cache, top_k=1)
        rewards[:, t] = discretizer.expectation(probs[:, 0], D - 2)
        rewards[:, t + 1] = discretizer.expectation(probs[:, 1], D - 1)
        scores = (rewards * discounts).sum(1).view(M, E * W)
        keep = (scores.topk(W, dim=1).indices + offsets).flatten()  # sorted: each episode's best plan first
        tokens, rewards = tokens[keep], rewards[keep]
        if cache is not None:
            cache.select(keep)
        if t < H - 1:
            tokens, _ = sample_tokens(model, tokens, obs_dim, budget, cache, args.k_obs, args.cdf_obs)
    return tokens.view(M, W, -1, D)[:, 0, -H:]


def planning_budget(model: TrajectoryGPT, args: Args) -> int:
    """The window the planner shows the model: max_context_transitions * D - 1 tokens (the code's max_block)."""
    return min(model.block_size, args.max_context_transitions * model.transition_dim - 1)


@torch.no_grad()
def evaluate_planner(model: TrajectoryGPT, discretizer: Discretizer, args: Args, device: torch.device, episodes: int,
                     seed: int, use_cache: bool = True, max_steps: int | None = None):
    """Episodes side by side, each env step one beam search over every live episode. The context is the last
    max_context_transitions real transitions (observation, executed action, reward, a placeholder value) and the
    current observation. Returns the episodes' returns, env steps planned per second, and the first step's actions."""
    import time

    from tqdm import tqdm

    model.eval()
    autocast = autocast_for(args.precision, device)
    obs_dim, act_dim, D = model.obs_dim, model.act_dim, model.transition_dim
    envs = [make_env(args.env) for _ in range(episodes)]
    horizon = max_steps or envs[0].spec.max_episode_steps or 1000
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    history = torch.zeros(episodes, horizon, D, dtype=torch.long, device=device)
    returns, alive, planning_s, planned, first_actions = np.zeros(episodes), np.ones(episodes, bool), 0.0, 0, None
    budget, sync = planning_budget(model, args), torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    bar = tqdm(total=horizon, unit="env step", desc="planning", dynamic_ncols=True, mininterval=1.0, leave=False,
               disable=not sys.stderr.isatty() and os.environ.get("OFFRL_PROGRESS") != "1")
    for t in range(horizon):
        running = np.flatnonzero(alive)
        state = torch.as_tensor(obs[running, :obs_dim], dtype=torch.float32, device=device)
        context = history[running, max(0, t - args.max_context_transitions):t].flatten(1)
        prefix = torch.cat([context, discretizer.tokens(state, slice(0, obs_dim))], 1)
        t0 = time.perf_counter()
        with autocast():
            plans = beam_plan(model, discretizer, prefix, args, budget, use_cache)
        action_dims = slice(obs_dim, obs_dim + act_dim)
        actions = discretizer.values(plans[:, 0, action_dims], action_dims)
        sync()
        planning_s, planned = planning_s + time.perf_counter() - t0, planned + len(running)
        executed = actions.cpu().numpy()
        first_actions = executed if first_actions is None else first_actions
        rewards = np.zeros(len(running))
        for j, i in enumerate(running):
            obs[i], rewards[j], term, trunc, _ = envs[i].step(executed[j])
            alive[i] = not (term or trunc)
        returns[running] += rewards
        reward_value = torch.tensor([[r, VALUE_PLACEHOLDER] for r in rewards], dtype=torch.float32, device=device)
        history[running, t] = discretizer.tokens(torch.cat([state, actions, reward_value], 1))
        bar.update(1)
        bar.set_postfix(live=int(alive.sum()), steps_per_s=f"{planned / planning_s:.3g}")
        if not alive.any():
            break
    bar.close()
    for env in envs:
        env.close()
    model.train()
    return returns, planned / planning_s, first_actions


# ---------------------------------------------------------------- settings and main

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


def official_settings(args: Args, kind: str | None) -> None:
    """Fill each unset option from the official table: the dataset's override, else the base setting."""
    override = OFFICIAL_OVERRIDES.get(f"{args.env}-{kind}", {})
    applied = {}
    for name, value in (OFFICIAL_BASE | override).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
            applied[name] = value
    if override:
        print(f"official settings for {args.env}-{kind}: "
              f"{', '.join(f'{k} {v}' for k, v in override.items() if k in applied)}", file=sys.stderr)


def check_settings(args: Args, transition_dim: int) -> None:
    """Stop on settings the model or the planner cannot run, naming the fix."""
    D = transition_dim
    if args.discretizer not in ("quantile", "uniform"):
        raise SystemExit(f"error: unknown --discretizer '{args.discretizer}'; choose quantile or uniform.")
    if not 2 <= args.n_bins <= 10_000 or args.seq_len < 2:
        raise SystemExit(f"error: --n-bins {args.n_bins} and --seq-len {args.seq_len}: need at least 2 of each.")
    if args.max_context_transitions < 2:
        raise SystemExit(f"error: --max-context-transitions {args.max_context_transitions}: the planner's window "
                         f"holds this many transitions minus one token, so it needs at least 2.")
    if args.max_context_transitions > args.seq_len:
        raise SystemExit(f"error: --max-context-transitions {args.max_context_transitions} needs a window of "
                         f"{args.max_context_transitions} x {D} - 1 = {args.max_context_transitions * D - 1} tokens, "
                         f"but the model's block size is {args.seq_len} x {D} - 1 = {args.seq_len * D - 1} "
                         f"(--seq-len {args.seq_len}); choose at most {args.seq_len}, or a longer --seq-len.")
    for name in ("horizon", "beam_width", "n_expand", "batch_size"):
        if getattr(args, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} {getattr(args, name)} must be at least 1.")
    for name in ("cdf_obs", "cdf_act"):
        if not 0.0 <= getattr(args, name) < 1.0:
            raise SystemExit(f"error: --{name.replace('_', '-')} {getattr(args, name)}: a probability mass in [0, 1).")
    if args.k_obs < 0 or args.k_act < 0:
        raise SystemExit("error: --k-obs and --k-act count tokens: 0 (no top-k filter) or more.")


def loss_weights(model: TrajectoryGPT, args: Args, device) -> tuple[torch.Tensor, dict]:
    """Each input position's loss weight, by the dimension it predicts (observation 1, --action-weight,
    --reward-weight, --value-weight), and for each part of a transition the positions that predict it (the logged
    per-part cross-entropies)."""
    obs_dim, act_dim, D = model.obs_dim, model.act_dim, model.transition_dim
    by_dim = torch.tensor([1.0] * obs_dim + [args.action_weight] * act_dim + [args.reward_weight, args.value_weight])
    target_dim = (torch.arange(model.block_size) + 1) % D  # input position j predicts dimension (j + 1) mod D
    weights = by_dim[target_dim].to(device)
    parts = {"obs_ce": target_dim < obs_dim, "action_ce": (target_dim >= obs_dim) & (target_dim < obs_dim + act_dim),
             "reward_ce": target_dim == D - 2, "value_ce": target_dim == D - 1}
    return weights, {name: torch.nonzero(where)[:, 0].to(device) for name, where in parts.items()}


def train_step(model: TrajectoryGPT, optimizer, schedule: TokenLrSchedule, windows: TokenWindows, weights, parts: dict,
               args: Args, autocast) -> dict:
    """One gradient step on a batch of windows: the weighted cross-entropy, the gradient clipped, then the lr set
    for the next step. Returns the loss, each part's mean cross-entropy and the lr."""
    inputs, targets, mask, n_tokens = windows.sample(args.batch_size)
    with autocast():
        logits = model(inputs)
    loss, ce = tt_loss(logits, targets, mask, weights)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
    optimizer.step()
    lr = schedule.step(n_tokens)
    masked = ce * mask
    part_ce = {name: masked[:, idx].sum() / mask[:, idx].sum().clamp(min=1) for name, idx in parts.items()}
    return {"loss": loss, **part_ce, "lr": torch.tensor(lr)}


def main(args: Args) -> dict:
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    set_seed(args.seed)
    device = pick_device(args.device)
    args.precision = pick_precision(args.precision, device)
    autocast = autocast_for(args.precision, device)
    data = load_data(args)
    official_settings(args, dataset_kind(args, data))
    obs_dim, act_dim = OBS_KEPT.get(args.env, data["observations"].shape[1]), data["actions"].shape[1]
    check_settings(args, obs_dim + act_dim + 2)
    env = make_env(args.env)
    max_path_length = env.spec.max_episode_steps or 1000
    env.close()
    windows = TokenWindows(data, args, obs_dim, max_path_length, device)

    model = TrajectoryGPT(obs_dim, act_dim, args).to(device)
    optimizer = torch.optim.AdamW(decay_groups(model, args.weight_decay), lr=args.lr, betas=args.betas)
    epoch_tokens = len(windows) * model.block_size  # the code's warm-up: one epoch of windows times the block size
    schedule = TokenLrSchedule(optimizer, args.lr, epoch_tokens, 20 * epoch_tokens, args.lr_decay)
    if args.total_steps is None:  # the code's budget: int(1e6 / windows * n_epochs_ref) epochs of full passes
        epochs = int(1e6 / len(windows) * args.n_epochs_ref)
        args.total_steps = max(1, epochs) * math.ceil(len(windows) / args.batch_size)
    run = Run("tt", args)
    run.write_config(device, data)
    weights, parts = loss_weights(model, args, device)

    def update(step: int) -> dict:
        return train_step(model, optimizer, schedule, windows, weights, parts, args, autocast)

    def evaluator() -> dict:
        returns, steps_per_s, _ = evaluate_planner(model, windows.discretizer, args, device, args.eval_episodes,
                                                   10_000 + 1000 * args.seed, use_cache=args.kv_cache)
        return {"eval/return_mean": returns.mean(), "eval/return_std": returns.std(),
                "eval/normalized_score": float(normalized_score(args.env, returns.mean())),
                "speed/plan_steps_per_s": steps_per_s}

    modules = {"model": model, "optimizer": optimizer, "schedule": schedule}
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
