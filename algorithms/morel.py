"""MOReL: model-based offline RL with a pessimistic MDP.

Kidambi, Rajeswaran, Netrapalli, Joachims 2020 (NeurIPS), "MOReL: Model-Based Offline Reinforcement Learning",
https://arxiv.org/abs/2005.05951; official code https://github.com/aravindr93/mjrl, branch `v2` (projects/morel/).

Idea: fit an ensemble of dynamics models to the data and optimise a policy (natural policy gradient, NPG) on model
rollouts in a pessimistic MDP: where the models disagree (the unknown state-action detector, USAD) the path goes to
an absorbing HALT state with a low reward, so the policy stays where the data vouches for the models.
    dynamics (each model i, MSE):  L_i = E_D || norm(s' - s) - MLP_i(norm(s), norm(a)) ||^2
    USAD:  disagreement(s, a) = max_{i, j} || f_i(s, a) - f_j(s, a) ||_2 > threshold  ->  HALT
    NPG:   theta <- theta + sqrt(delta / g^T F^-1 g) F^-1 g,   g = grad_theta E[ log pi(a|s) A_GAE(s, a) ]
Defaults are the official code's two configs (`--config`: brac = configs/hopper_v3_morel.txt for the noisy sets pure
/ eps / gauss, d4rl = configs/d4rl_hopper_medium.txt for the D4RL kinds; auto picks by the data's kind): 4 models
(512, 512) ReLU predicting s' - s, normalised by mean and mean absolute deviation, Adam 1e-3, minibatch 1000 / 256,
100 / 25 epochs, each model its own init and order; threshold = max disagreement over the data / pessimism_coef
(0.5 / 3.0); reward and termination known; mjrl's NPG: a (64, 64) tanh Gaussian policy, last layer scaled by 0.01,
log-std from -0.25 clamped to [-2 / -1, 1], behaviour-cloned first (MSE, 5 epochs); per iteration 50 paths per model
from dataset start states, horizon 1000 / 700, GAE (0.999, 0.97) on a (128, 128) ReLU baseline, CG 25 / 20
iterations (damping 1e-3), delta 0.02; 500 iterations. Velocities are scaled by 0.02 where models and policy work
(the code's hopper obs_mask, here on every env; `--velocity-scale 1`: unscaled).
`--total-steps` counts NPG iterations here, and `--batch-size` is the minibatch of the BC init and the baseline fit.
Departures from the official code, each with the flag that restores it where one exists:
  - a path halts at the first step whose disagreement exceeds the threshold: that step keeps its reward plus
    `--halt-reward` (code: 0) and the path ends as terminal. The code marks every path non-terminal whenever
    pessimism is on (model_based_npg.py:165), so GAE bootstraps past a fall: not copied. `--halt-reward paper` is
    the paper's absorbing HALT, whose reward r_min(D) - kappa recurs (discounted) at every step left to the horizon;
  - the paper's threshold, mean + beta std of the data's disagreement: `--threshold-rule paper --beta B`;
  - no action repeat: the brac config repeats each action twice; this project's data is at the env's control rate,
    so the brac horizon is 1000 model steps (`--horizon 500`: the code's count); gamma and lambda stay per step;
  - the reward is the v5 env's from observations (forward velocity: the mean of the x velocities in s and s') where
    the code's hopper file uses s alone; coarse on halfcheetah (long step) and ant (contact cost not observed):
    there `--learn-reward` fits a reward head. Termination is the v5 healthy rule on s' (the code's: on s);
  - every transition is used for the fit and the threshold (the code drops each path's last one), and paths are
    neither dropped below 5 steps nor padded to 4 (no flag);
  - the last policy is the result (the code keeps the best by real-env score, evaluated on 4 episodes each
    iteration; `--eval-every 1 --eval-episodes 4` evaluates as it does);
  - the models get the planner's action clipped to [-1, 1] as the env applies it, except on data recorded unclipped
    (mjrl's convention), whose models learn the env's clipping; models fitted on in-range data extrapolate past +-1
    and the code's planner exploits them (benchmark/results/morel.md). `--clip-model-actions False`: the code's.
Data convention: the models learn s' for every transition; terminals and timeouts end dataset paths, whose first
states are the start states; the pessimistic MDP terminates where the env would. The `*-unclipped` kinds'
actions stay as recorded (mjrl's convention): models and BC start learn the action drawn, which the env clipped.
Resume: `--resume` continues an interrupted fit (checkpoint.pt every `--fit-checkpoint-every` epochs); the fitted
models go to RUN/dynamics.pt, kept after the run, which `--dynamics-from` reuses. Results: benchmark/results/morel.md.

    python algorithms/morel.py --env hopper --dataset pure
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# the official configs: BRAC-style noisy sets (hopper_v3_morel.txt) and D4RL kinds (d4rl_hopper_medium.txt)
# (brac's horizon: the code's 500 steps of action repeat 2 on data collected with repeat 2, i.e. 1000 env steps)
CONFIGS = {"brac": dict(pessimism_coef=0.5, fit_batch=1000, fit_epochs=100, min_log_std=-2.0, horizon=1000, cg_iters=25),
           "d4rl": dict(pessimism_coef=3.0, fit_batch=256, fit_epochs=25, min_log_std=-1.0, horizon=700, cg_iters=20)}
NOISY_KINDS = ("pure", "eps-1", "eps-3", "gauss-1", "gauss-3")
# observation layout of the v5 envs: the first n entries are positions, the rest velocities
N_POSITIONS = {"hopper": 5, "walker2d": 8, "halfcheetah": 8, "ant": 13}
KAPPA = {"hopper": 50.0, "halfcheetah": 200.0, "walker2d": 30.0, "ant": 100.0}  # the paper's HALT penalty


@dataclass
class Args:
    # integer options whose help gives 0 a meaning (every other size or count must be >= 1)
    may_be_zero: ClassVar[tuple[str, ...]] = ("fit_checkpoint_every", "bc_epochs")
    config: str = "auto"
    """brac or d4rl: the official config whose values fill the options left unset; auto: by the data's kind"""
    n_models: int = 4
    """dynamics models in the ensemble"""
    model_hidden: int = 512
    """width of the 2 hidden layers of each dynamics model (the paper: 1024 for halfcheetah)"""
    fit_lr: float = 1e-3
    """Adam learning rate of the dynamics fit"""
    fit_batch: int | None = None
    """dynamics minibatch (config: 1000 brac, 256 d4rl)"""
    fit_epochs: int | None = None
    """dynamics epochs over the data (config: 100 brac, 25 d4rl)"""
    fit_checkpoint_every: int = 5
    """write checkpoint.pt every this many dynamics epochs, so --resume continues an interrupted fit (0: never)"""
    pessimism_coef: float | None = None
    """threshold = max disagreement over the dataset / this (config: 0.5 brac, 3.0 d4rl)"""
    threshold_rule: str = "code"
    """code: max disagreement / pessimism_coef; paper: mean + beta * std of the disagreement over the dataset"""
    beta: float = 1.0
    """beta of the paper's threshold rule"""
    halt_reward: str = "0"
    """reward added once at the halting step: a number (code: 0); or 'paper', the paper's absorbing HALT state, whose
    reward r_min(D) - kappa recurs at every step left to the horizon (added at the halting step, discounted)"""
    clip_model_actions: bool | None = None
    """True: feed the models the sampled action clipped to the env's bounds [-1, 1], as the env applies it; False:
    the code's, clamped at +-100 only. Unset: True, unless the data records its actions unclipped (mjrl's
    convention), whose models learned from the data what the env's clipping does"""
    dynamics_from: str | None = None
    """dynamics.pt (or a checkpoint.pt written after the fit) of an earlier morel.py run on the same data: take its
    fitted models and skip the fit (the threshold is recomputed with this run's options), so planner variants share
    one fit"""
    learn_reward: bool = False
    """fit a reward head on (s, a, s') instead of the known reward (not needed for hopper, walker2d, halfcheetah)"""
    velocity_scale: float = 0.02
    """velocities are multiplied by this in the model's and policy's state space (the code's obs_mask)"""
    policy_hidden: int = 64
    """width of the policy's 2 tanh hidden layers"""
    init_log_std: float = -0.25
    """the policy's initial log-std"""
    min_log_std: float | None = None
    """lower clamp of the log-std (config: -2 brac, -1 d4rl)"""
    bc_epochs: int = 5
    """behaviour-cloning epochs that initialise the policy (0: none)"""
    paths_per_model: int = 50
    """model rollouts per model per iteration, from the same dataset start states"""
    horizon: int | None = None
    """model rollout length in model steps (config: 1000 brac, the code's 500 with action repeat 2; 700 d4rl)"""
    gamma: float = 0.999
    """discount of the planner"""
    gae_lambda: float = 0.97
    """GAE lambda"""
    step_size: float = 0.02
    """NPG normalised step size delta: alpha = sqrt(delta / g^T F^-1 g)"""
    cg_iters: int | None = None
    """conjugate-gradient iterations (config: 25 brac, 20 d4rl)"""
    cg_damping: float = 1e-3
    """damping added to the Fisher matrix"""
    # common options: the same name and meaning in every script
    env: str | None = None
    """hopper, halfcheetah, walker2d or ant (gymnasium MuJoCo v5); unset: hopper, or a Minari dataset's own env"""
    dataset: str = "pure"
    """pure, eps-1, eps-3, gauss-1, gauss-3 (the paper's table) or random, medium, medium-replay, ..."""
    dataset_path: str | None = None
    """an HDF5 file in D4RL layout (ours or an original D4RL file) instead of the built dataset"""
    minari_id: str | None = None
    """a Minari dataset id, loaded locally from MINARI_DATASETS_PATH"""
    seed: int = 0
    """random seed (torch, numpy, evaluation episodes)"""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda"""
    total_steps: int = 500
    """here: NPG iterations (each one batch of model rollouts and one natural-gradient step)"""
    batch_size: int = 256
    """here: the minibatch of the behaviour-cloning init and of the baseline fit (the NPG step uses every sample)"""
    eval_every: int = 10
    """evaluate every this many iterations (0: only at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation (0: no evaluation at all)"""
    log_every: int = 1
    """write training metrics every this many iterations"""
    checkpoint_every: int = 10
    """write checkpoint.pt every this many iterations, for --resume (the fitted models are saved first)"""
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


class EnsembleLinear(nn.Module):
    """`n` independent linear layers in one batched matmul: (n, N, d_in) -> (n, N, d_out); nn.Linear's init."""

    def __init__(self, n: int, d_in: int, d_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class DynamicsEnsemble(nn.Module):
    """n models f_i(s, a) = s + denorm(MLP_i(norm(s), norm(a))), predicting the state change; inputs and targets
    normalised by the data's mean and mean absolute deviation (the code's shift and scale). Optionally a reward
    head per model on (s, a, s'). The threshold of the disagreement is a buffer, saved with the weights."""

    def __init__(self, obs_dim: int, act_dim: int, n: int, hidden: int, learn_reward: bool):
        super().__init__()
        dims = [obs_dim + act_dim, hidden, hidden, obs_dim + (1 if learn_reward else 0)]
        self.layers = nn.ModuleList(EnsembleLinear(n, a, b) for a, b in zip(dims[:-1], dims[1:]))
        for name, size in (("in_shift", obs_dim + act_dim), ("in_scale", obs_dim + act_dim), ("out_shift", dims[-1]),
                           ("out_scale", dims[-1])):
            self.register_buffer(name, torch.zeros(size) if "shift" in name else torch.ones(size))
        self.register_buffer("threshold", torch.tensor(float("inf")))
        self.n, self.obs_dim = n, obs_dim

    def set_normalisers(self, obs, actions, targets):
        x = torch.cat([obs, actions], -1)
        for (shift, scale), v in ((("in_shift", "in_scale"), x), (("out_shift", "out_scale"), targets)):
            mean = v.mean(0)
            getattr(self, shift).copy_(mean)
            getattr(self, scale).copy_((v - mean).abs().mean(0))

    def forward_normalised(self, x):
        """The networks on normalised (n, N, d) inputs: normalised outputs."""
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        return self.layers[-1](x)

    def forward(self, obs, actions):
        """Every model on the same batch: (B, D), (B, A) -> next states (n, B, D) and rewards (n, B) or None."""
        x = (torch.cat([obs, actions], -1) - self.in_shift) / (self.in_scale + 1e-8)
        out = self.forward_normalised(x.expand(self.n, -1, -1)) * (self.out_scale + 1e-8) + self.out_shift
        next_obs = obs + out[..., :self.obs_dim]
        return next_obs, (out[..., self.obs_dim] if out.shape[-1] > self.obs_dim else None)


def disagreement(next_obs):
    """USAD's disagreement: max over model pairs of || f_i - f_j ||_2, for predictions (n, B, D) -> (B,)."""
    n = next_obs.shape[0]
    i, j = torch.triu_indices(n, n, 1)
    return (next_obs[i] - next_obs[j]).norm(dim=-1).max(0).values


def threshold_from(disagreements, rule: str, pessimism_coef: float, beta: float):
    """code: max / pessimism_coef; paper: mean + beta * std (of the disagreement on every dataset transition)."""
    if rule == "code":
        return disagreements.max() / pessimism_coef
    return disagreements.mean() + beta * disagreements.std()


class FitProgress:
    """How far the dynamics fit got: epochs done and seconds spent (saved in the checkpoint beside the weights)."""

    def __init__(self):
        self.epochs, self.seconds = 0, 0.0

    def state_dict(self) -> dict:
        return {"epochs": self.epochs, "seconds": self.seconds}

    def load_state_dict(self, state: dict) -> None:
        self.epochs, self.seconds = int(state["epochs"]), float(state["seconds"])


def fit_dynamics(model: DynamicsEnsemble, optimizer, obs, actions, targets, batch: int, epochs: int,
                 progress: FitProgress, device, checkpoint=None, checkpoint_every: int = 0):
    """MSE in normalised target space; each model draws its own permutation every epoch (remainder dropped).
    Starts at epoch `progress.epochs` (a resumed fit) and calls `checkpoint()` every `checkpoint_every` epochs."""
    from tqdm import tqdm

    model.set_normalisers(obs, actions, targets)
    x = (torch.cat([obs, actions], -1) - model.in_shift) / (model.in_scale + 1e-8)
    y = (targets - model.out_shift) / (model.out_scale + 1e-8)
    per_epoch = len(x) // batch
    bar = tqdm(total=epochs * per_epoch, initial=progress.epochs * per_epoch, unit="batch", desc="dynamics fit",
               mininterval=2.0, disable=not sys.stderr.isatty() and os.environ.get("OFFRL_PROGRESS") != "1")
    loss = torch.zeros(())
    while progress.epochs < epochs:
        t0 = time.perf_counter()
        order = torch.argsort(torch.rand(model.n, len(x), device=device), dim=1)  # one permutation per model
        for k in range(per_epoch):
            idx = order[:, k * batch:(k + 1) * batch]
            loss = ((model.forward_normalised(x[idx]) - y[idx]) ** 2).mean(-1).mean(-1).sum()  # per-model MSE, summed
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            bar.update(1)
        bar.set_postfix(loss=f"{loss.item() / model.n:.4g}")
        progress.epochs, progress.seconds = progress.epochs + 1, progress.seconds + time.perf_counter() - t0
        if bar.disable:  # a log file: a plain line per epoch instead of the bar
            print(f"dynamics fit epoch {progress.epochs}/{epochs}: loss {loss.item() / model.n:.4g}, "
                  f"{time.perf_counter() - t0:.0f} s/epoch", flush=True)
        if checkpoint and checkpoint_every and progress.epochs % checkpoint_every == 0 and progress.epochs < epochs:
            checkpoint()
    bar.close()
    return loss.detach() / model.n


def load_fitted_dynamics(model: DynamicsEnsemble, path: str, obs, actions, targets):
    """Load the models of another run's dynamics.pt (or a checkpoint.pt written after its fit) into `model`; returns
    their fit loss on this run's data, which also shows that the file's models were fitted to it (normalisers
    included)."""
    try:
        saved = torch.load(path, weights_only=True, map_location="cpu")
    except (OSError, RuntimeError) as e:
        raise SystemExit(f"error: --dynamics-from {path}: cannot read it as a checkpoint ({e}).") from None
    if "dynamics" not in saved or "fit_progress" in saved:
        raise SystemExit(f"error: --dynamics-from {path} holds no finished fit (a morel.py checkpoint written after "
                         "the dynamics fit has the key 'dynamics' and no 'fit_progress').")
    try:
        model.load_state_dict(saved["dynamics"])
    except RuntimeError as e:
        raise SystemExit(f"error: --dynamics-from {path}: its models do not match this run's options ({e}).") from None
    stride = max(len(obs) // 100_000, 1)  # the loss on at most ~100k evenly spaced rows: a check, not a fit
    with torch.no_grad():
        x = (torch.cat([obs[::stride], actions[::stride]], -1) - model.in_shift) / (model.in_scale + 1e-8)
        y = (targets[::stride] - model.out_shift) / (model.out_scale + 1e-8)
        per_model = torch.stack([((model.forward_normalised(x[i:i + 8192].expand(model.n, -1, -1)) - y[i:i + 8192]) ** 2).mean(-1).sum(-1)
                                 for i in range(0, len(x), 8192)]).sum(0) / len(x)
    return per_model.mean()


def known_reward(env: str, obs, actions, next_obs, velocity_scale: float):
    """r(s, a, s') of the gymnasium MuJoCo v5 envs, from (velocity-scaled) observations. The env's forward reward
    is the x displacement over the step divided by its duration; the mean of the x velocities in s and s'
    estimates it. Plus the healthy reward where the env pays one (v5: only while s' is healthy), minus the
    control cost of the clipped action."""
    ctrl = (actions.clamp(-1.0, 1.0) ** 2).sum(-1)
    x_velocity = N_POSITIONS[env]  # the x velocity is the first velocity entry
    velocity = 0.5 * (obs[..., x_velocity] + next_obs[..., x_velocity]) / velocity_scale
    healthy, ctrl_weight = {"hopper": (1.0, 1e-3), "walker2d": (1.0, 1e-3), "halfcheetah": (0.0, 0.1),
                            "ant": (1.0, 0.5)}[env]
    return velocity + healthy * (~known_termination(env, next_obs, velocity_scale)).float() - ctrl_weight * ctrl


def known_termination(env: str, next_obs, velocity_scale: float = 1.0):
    """Whether s' is unhealthy, where the v5 env terminates: height, torso angle and state bounds (on the unscaled
    state: positions are never scaled, velocities are divided back)."""
    if env == "hopper":
        z, angle = next_obs[..., 0], next_obs[..., 1]
        rest = torch.cat([next_obs[..., 1:5], next_obs[..., 5:] / velocity_scale], -1)
        return ~((z > 0.7) & (angle.abs() < 0.2) & (rest.abs() < 100).all(-1))
    if env == "walker2d":
        z, angle = next_obs[..., 0], next_obs[..., 1]
        return ~((z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0))
    if env == "halfcheetah":
        return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)
    z = next_obs[..., 0]  # ant
    return ~((z >= 0.2) & (z <= 1.0) & torch.isfinite(next_obs).all(-1))


class GaussianMLPPolicy(nn.Module):
    """pi(a|s) = N(MLP(s), exp(log_std)^2): 2 tanh hidden layers, last layer scaled by 0.01 at init,
    state-independent log-std (mjrl's GaussianMLP)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, init_log_std: float):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, act_dim))
        with torch.no_grad():
            self.net[-1].weight.mul_(0.01)
            self.net[-1].bias.mul_(0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), init_log_std))

    def log_prob(self, obs, actions):
        mean = self.net(obs)
        return (-0.5 * ((actions - mean) / self.log_std.exp()) ** 2 - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    def forward(self, obs):
        """The deterministic action used for evaluation: the mean."""
        return self.net(obs)


def mean_kl(policy: GaussianMLPPolicy, obs, old_mean, old_log_std):
    """E_s KL(pi_old(.|s) || pi(.|s)) for diagonal Gaussians (old detached): the Fisher matrix is its Hessian."""
    mean, log_std = policy.net(obs), policy.log_std
    kl = log_std - old_log_std + (old_log_std.exp() ** 2 + (old_mean - mean) ** 2) / (2 * log_std.exp() ** 2) - 0.5
    return kl.sum(-1).mean()


@torch.no_grad()
def fisher_vector_product(policy: GaussianMLPPolicy, obs, damping: float):
    """v -> (F + damping I) v, F the Hessian of mean_kl at the current parameters (mjrl differentiates the KL twice),
    here in closed form: at theta = theta_old the KL's Hessian is the Fisher of the Gaussian,
        F = blockdiag( 1/N sum_s J_s^T diag(1 / sigma^2) J_s ,  2 I )   (J_s: the mean's Jacobian; 2 I: log-std),
    so F v is one forward-mode pass through the tanh MLP (J v) and one reverse pass (J^T u), written out layer by
    layer: the same matrix as the double backward up to float rounding. The (N, width) work buffers are allocated
    once for all the CG iterations, and each layer's input is kept transposed for the weight-gradient products."""
    linears = [m for m in policy.net if isinstance(m, nn.Linear)]
    inputs, slopes = [obs], []  # each linear layer's input, and tanh' = 1 - tanh^2 after each hidden layer
    for layer in linears[:-1]:
        hidden = torch.tanh(layer(inputs[-1]))
        inputs.append(hidden)
        slopes.append(1.0 - hidden * hidden)
    inputs_t = [x.T.contiguous() for x in inputs]  # (width, N): a row-major operand for sum_s x_s^T u_s
    forward_buf = [obs.new_empty(len(obs), layer.out_features) for layer in linears]
    backward_buf = [obs.new_empty(len(obs), layer.in_features) for layer in linears[1:]]
    inv_var_over_n = torch.exp(-2.0 * policy.log_std) / len(obs)
    sizes = [p.numel() for p in policy.parameters()]  # log_std first, then the net's (weight, bias) pairs

    @torch.no_grad()
    def product(v):
        v_log_std, *v_net = v.split(sizes)
        tangent = None  # J v, layer by layer
        for i, layer in enumerate(linears):
            out = torch.mm(inputs[i], v_net[2 * i].view_as(layer.weight).T, out=forward_buf[i]).add_(v_net[2 * i + 1])
            if tangent is not None:
                out.addmm_(tangent, layer.weight.T)
            tangent = out.mul_(slopes[i]) if i < len(slopes) else out
        grad_out, grads = tangent.mul_(inv_var_over_n), []  # u = diag(1 / sigma^2) J v / N, then J^T u
        for i in reversed(range(len(linears))):
            grads = [(inputs_t[i] @ grad_out).T, grad_out.sum(0)] + grads
            if i:
                grad_out = torch.mm(grad_out, linears[i].weight, out=backward_buf[i - 1]).mul_(slopes[i - 1])
        return torch.cat([2.0 * v_log_std, *(g.reshape(-1) for g in grads)]) + damping * v

    return product


def gae(rewards, values, alive, terminal, gamma: float, lam: float):
    """Generalised advantage estimation on paths (P, H); `alive[p, t]` marks real steps. After a path's last real
    step the value is 0 where it terminated or halted (`terminal[p]`) and its last value where the horizon cut it
    (mjrl's b_T = b_{T-1}):  delta_t = r_t + gamma b_{t+1} - b_t,  A_t = sum_k (gamma lam)^k delta_{t+k};
    also the Monte Carlo returns G_t = sum_k gamma^k r_{t+k} that the baseline is fitted to."""
    P, H = rewards.shape
    last = (alive.sum(1) - 1).clamp(min=0)  # each path's last real step
    bootstrap = torch.where(terminal, 0.0, values.gather(1, last.unsqueeze(1)).squeeze(1))
    adv, ret = torch.zeros_like(rewards), torch.zeros_like(rewards)
    zero = torch.zeros(P, device=rewards.device)
    next_adv, next_ret, next_value = zero, zero, zero
    for t in reversed(range(H)):
        is_last = last == t
        next_value = torch.where(is_last, bootstrap, next_value)
        next_adv, next_ret = torch.where(is_last, 0.0, next_adv), torch.where(is_last, 0.0, next_ret)
        delta = rewards[:, t] + gamma * next_value - values[:, t]
        next_adv = torch.where(alive[:, t], delta + gamma * lam * next_adv, 0.0)
        next_ret = torch.where(alive[:, t], rewards[:, t] + gamma * next_ret, 0.0)
        adv[:, t], ret[:, t], next_value = next_adv, next_ret, values[:, t]
    return adv, ret


def conjugate_gradient(Av, b, iters: int, tol: float = 1e-10):
    """Solve A x = b for symmetric positive definite A given as products Av(v), warm-started at x = b as mjrl's
    cg_solve; stops after `iters` iterations or once r^T r < tol."""
    x = b.clone()
    r = b - Av(x)
    p, rr = r.clone(), r @ r
    for _ in range(iters):
        Ap = Av(p)
        step = rr / (p @ Ap)
        x, r = x + step * p, r - step * Ap
        rr_new = r @ r
        p, rr = r + (rr_new / rr) * p, rr_new
        if rr < tol:
            break
    return x


class Baseline(nn.Module):
    """V(s, t): (128, 128) ReLU on clip(s, -10, 10) / 10 and (t / 1000)^k for k = 1..4 (mjrl's MLPBaseline)."""

    def __init__(self, obs_dim: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + 4, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))

    @staticmethod
    def features(obs, t):
        tt = (t.float() / 1000.0).unsqueeze(-1)
        return torch.cat([obs.clamp(-10, 10) / 10, tt, tt ** 2, tt ** 3, tt ** 4], -1)

    def forward(self, obs, t):
        return self.net(self.features(obs, t)).squeeze(-1)


def halt_rewards(value: float, absorbing: bool, horizon: int, gamma: float) -> torch.Tensor:
    """What a path earns for halting at step t, t = 0 .. H-1. The code: `value` once. The paper's P-MDP: HALT is
    absorbing with reward `value` at every step, so halting at t adds its discounted stay until the horizon,
    value * sum_{k=1}^{H-1-t} gamma^k = value * gamma (1 - gamma^(H-1-t)) / (1 - gamma)."""
    if not absorbing:
        return torch.full((horizon,), value)
    left = torch.arange(horizon - 1, -1, -1, dtype=torch.float64)  # steps after t up to the horizon: H-1-t
    return (value * gamma * (1 - gamma ** left) / (1 - gamma)).float()


@torch.no_grad()
def model_rollouts(model: DynamicsEnsemble, policy: GaussianMLPPolicy, starts, args: Args, env: str, halt_reward):
    """All paths side by side: path p lives in model p // paths_per_model, and every step runs all models on all
    paths in one forward, which gives the disagreement too. A path ends at the first step whose next state is
    unhealthy, or whose (s, a) the models disagree on beyond the threshold (HALT: that step is kept, with
    halt_reward[t] added, see halt_rewards). Returns obs (P, H, D), actions (P, H, A), rewards (P, H), alive (P, H),
    terminal (P,), halted (P,)."""
    P, H = len(starts), args.horizon
    path_model = torch.arange(P, device=starts.device) // args.paths_per_model  # the model each path lives in
    obs = torch.zeros(P, H, starts.shape[1], device=starts.device)
    actions = torch.zeros(P, H, policy.log_std.shape[0], device=starts.device)
    rewards, alive = torch.zeros(P, H, device=starts.device), torch.zeros(P, H, dtype=torch.bool, device=starts.device)
    running = torch.ones(P, dtype=torch.bool, device=starts.device)  # the paths that have not ended yet
    terminal, halted = torch.zeros_like(running), torch.zeros_like(running)
    state = starts
    for t in range(H):
        action = (policy(state) + policy.log_std.exp() * torch.randn_like(actions[:, 0])).clamp(-100, 100)
        predicted, predicted_rewards = model(state, action.clamp(-1.0, 1.0) if args.clip_model_actions else action)
        next_state = predicted[path_model, torch.arange(P)].clamp(-100, 100)
        if predicted_rewards is not None:
            reward = predicted_rewards[path_model, torch.arange(P)]
        else:
            reward = known_reward(env, state, action, next_state, args.velocity_scale)
        halt = disagreement(predicted) > model.threshold
        done = known_termination(env, next_state, args.velocity_scale)
        obs[:, t], actions[:, t], alive[:, t] = state, action, running
        rewards[:, t] = torch.where(running, reward + torch.where(halt, halt_reward[t], 0.0), 0.0)
        halted |= running & halt
        terminal |= running & (halt | done)
        running = running & ~(halt | done)
        state = next_state
        if t % 50 == 49 and not running.any():  # every path has ended (checked now and then: it syncs the device)
            break
    return obs, actions, rewards, alive, terminal, halted


def npg_step(policy: GaussianMLPPolicy, obs, actions, advantages, args: Args):
    """One natural policy gradient step: g = grad E[log pi(a|s) A], x = (F + damping I)^-1 g by CG with F the
    Hessian of the mean KL, theta <- theta + sqrt(delta / g^T x) x, then log-std clamped. Returns (alpha, kl)."""
    params = [p for p in policy.parameters()]
    surrogate = (policy.log_prob(obs, actions) * advantages).mean()
    g = torch.cat([v.reshape(-1) for v in torch.autograd.grad(surrogate, params)])
    with torch.no_grad():
        old_mean, old_log_std = policy.net(obs), policy.log_std.detach().clone()
    x = conjugate_gradient(fisher_vector_product(policy, obs, args.cg_damping), g.detach(), args.cg_iters)
    alpha = torch.sqrt((args.step_size / (g @ x + 1e-10)).abs())
    with torch.no_grad():
        offset = 0
        for p in params:
            p += alpha * x[offset:offset + p.numel()].view_as(p)
            offset += p.numel()
        policy.log_std.clamp_(args.min_log_std, 1.0)
        kl = mean_kl(policy, obs, old_mean, old_log_std)
    return alpha, kl


def resolve_config(args: Args, data: dict) -> None:
    """Fill the options left unset with the official config's values (`--config`, or `auto`: by the data's kind)
    and --clip-model-actions by the data's action convention, so config.json records them; check the planner's."""
    kind = dataset_kind(args, data)
    if args.config not in ("auto", *CONFIGS):
        raise SystemExit(f"error: unknown --config '{args.config}'; choose auto, {', '.join(CONFIGS)}.")
    config = CONFIGS[("brac" if kind in NOISY_KINDS else "d4rl") if args.config == "auto" else args.config]
    for name, value in config.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.clip_model_actions is None:
        args.clip_model_actions = str(data["attrs"].get("actions_recorded", "as applied")) != "unclipped"
    if args.pessimism_coef <= 0:
        raise SystemExit(f"error: --pessimism-coef {args.pessimism_coef} must be > 0 (the threshold is max disagreement / it).")
    if args.horizon <= 0:
        raise SystemExit(f"error: --horizon {args.horizon} must be at least 1 model step.")
    if args.threshold_rule not in ("code", "paper"):
        raise SystemExit(f"error: unknown --threshold-rule '{args.threshold_rule}'; choose code or paper.")


@dataclass
class ScaledData:
    """The dataset as tensors in the space where the models, the disagreement and the policy work: every state's
    velocities multiplied by --velocity-scale (obs_scale holds the factor of each state entry)."""
    obs: torch.Tensor
    actions: torch.Tensor
    next_obs: torch.Tensor
    rewards: torch.Tensor
    starts: torch.Tensor  # the first state of every dataset path
    obs_scale: torch.Tensor


def scale_data(data: dict, args: Args, device) -> ScaledData:
    """The loaded dataset in the scaled state space, and the start state of every dataset path."""
    obs_scale = torch.ones(data["observations"].shape[1], device=device)
    obs_scale[N_POSITIONS[args.env]:] = args.velocity_scale

    def to_tensor(x):
        return torch.as_tensor(np.asarray(x, np.float32), device=device)

    obs, actions = to_tensor(data["observations"]) * obs_scale, to_tensor(data["actions"])
    next_obs, rewards = to_tensor(data["next_observations"]) * obs_scale, to_tensor(data["rewards"])
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    starts = obs[np.r_[0, ends[ends + 1 < len(obs)] + 1]]
    return ScaledData(obs, actions, next_obs, rewards, starts, obs_scale)


def halt_reward_schedule(args: Args, rewards, device) -> torch.Tensor:
    """--halt-reward as the reward for halting at each step t of the horizon (see halt_rewards)."""
    try:
        halt_value = float(rewards.min() - KAPPA[args.env]) if args.halt_reward == "paper" else float(args.halt_reward)
    except ValueError:
        raise SystemExit(f"error: --halt-reward '{args.halt_reward}' is neither a number nor 'paper'.") from None
    return halt_rewards(halt_value, args.halt_reward == "paper", args.horizon, args.gamma).to(device)


def fit_or_load_dynamics(model: DynamicsEnsemble, run: Run, data: ScaledData, args: Args, device, resumed):
    """Fit the ensemble here, continuing the fit that `resumed` (a checkpoint written during it) left off, or take
    another run's fitted models (--dynamics-from). Returns the fit loss and the fit's seconds."""
    fit_optimizer = torch.optim.Adam(model.parameters(), lr=args.fit_lr, fused=True)
    fit_state = {"dynamics": model, "fit_optimizer": fit_optimizer, "fit_progress": FitProgress()}
    if resumed is not None:
        for key, module in fit_state.items():
            module.load_state_dict(resumed[key])
        torch.set_rng_state(resumed["torch_rng"])
        run.wall_offset = resumed["wall_s"]
        (run.dir / "metrics.jsonl").unlink(missing_ok=True)  # nothing is logged before the fit ends
        print(f"resumed the dynamics fit of {run.dir} after epoch {fit_state['fit_progress'].epochs}", file=sys.stderr)
    targets = data.next_obs - data.obs
    if args.learn_reward:
        targets = torch.cat([targets, data.rewards[:, None]], -1)
    if args.dynamics_from:
        return load_fitted_dynamics(model, args.dynamics_from, data.obs, data.actions, targets), 0.0
    fit_loss = fit_dynamics(model, fit_optimizer, data.obs, data.actions, targets, args.fit_batch, args.fit_epochs,
                            fit_state["fit_progress"], device, lambda: run.save_checkpoint(0, fit_state, 0.0),
                            args.fit_checkpoint_every)
    return fit_loss, fit_state["fit_progress"].seconds


@torch.no_grad()
def set_threshold(model: DynamicsEnsemble, data: ScaledData, args: Args) -> torch.Tensor:
    """USAD's threshold from the disagreement on every dataset (s, a); returns those disagreements."""
    disagreements = torch.cat([disagreement(model(obs, actions)[0])
                               for obs, actions in zip(data.obs.split(8192), data.actions.split(8192))])
    model.threshold.copy_(threshold_from(disagreements, args.threshold_rule, args.pessimism_coef, args.beta))
    return disagreements


def behaviour_clone(policy: GaussianMLPPolicy, data: ScaledData, args: Args, device) -> None:
    """The policy's init: MSE of its mean to the data's actions, --bc-epochs epochs of --batch-size minibatches."""
    bc_optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    for _ in range(args.bc_epochs * (len(data.obs) // args.batch_size)):
        idx = torch.randint(0, len(data.obs), (args.batch_size,), device=device)
        bc_loss = ((policy(data.obs[idx]) - data.actions[idx]) ** 2).mean()
        bc_optimizer.zero_grad(set_to_none=True)
        bc_loss.backward()
        bc_optimizer.step()


def prepare_planner(run: Run, modules: dict, data: ScaledData, args: Args, device, resumed) -> None:
    """Everything before the first NPG iteration: the fitted models, their threshold and the BC init, logged as
    step 0 and checkpointed (so the fitted models survive a crash in the planning phase)."""
    model, policy = modules["dynamics"], modules["policy"]
    fit_loss, fit_s = fit_or_load_dynamics(model, run, data, args, device, resumed)
    disagreements = set_threshold(model, data, args)
    behaviour_clone(policy, data, args, device)
    run.log(0, {"train/dynamics_loss": fit_loss, "train/threshold": model.threshold,
                "train/disc_max": disagreements.max(), "train/disc_mean": disagreements.mean(),
                "speed/model_fit_s": fit_s})
    run.save_checkpoint(0, modules, 0.0)
    # train() reloads this checkpoint under --resume and takes its wall time as the time so far: count from now
    run.wall_offset, run.t0 = run.wall(), time.time()


def save_dynamics(run: Run, model: DynamicsEnsemble, resumed, args: Args) -> None:
    """The fitted models alone in RUN/dynamics.pt, for --dynamics-from: unlike checkpoint.pt it stays when the run
    ends. Under --resume of the planning phase the models are still in the checkpoint `resumed`, not in `model`."""
    if args.dynamics_from or (run.dir / "dynamics.pt").exists():
        return
    fitted = model.state_dict() if resumed is None or "fit_progress" in resumed else resumed["dynamics"]
    atomic_write(run.dir / "dynamics.pt", lambda tmp: torch.save({"dynamics": fitted}, tmp))


def npg_iteration(modules: dict, data: ScaledData, halt_reward, args: Args, device) -> dict:
    """One planner iteration: model rollouts from dataset start states, GAE on the baseline, the NPG step, then one
    epoch of MSE for the baseline."""
    model, policy, baseline, baseline_opt = (modules[k] for k in ("dynamics", "policy", "baseline", "baseline_opt"))
    start_states = data.starts[torch.randint(0, len(data.starts), (args.paths_per_model,), device=device)]
    path_obs, path_actions, path_rewards, alive, terminal, halted = model_rollouts(
        model, policy, start_states.repeat(args.n_models, 1), args, args.env, halt_reward)
    path_steps = torch.arange(args.horizon, device=device).expand(len(path_obs), -1)
    with torch.no_grad():
        values = baseline(path_obs, path_steps) * alive
    path_advantages, path_returns = gae(path_rewards, values, alive, terminal, args.gamma, args.gae_lambda)
    # the samples: every real step of every path
    obs, actions, adv, returns, steps = (x[alive] for x in (path_obs, path_actions, path_advantages, path_returns,
                                                             path_steps))
    adv = (adv - adv.mean()) / (adv.std() + 1e-6)
    alpha, kl = npg_step(policy, obs, actions, adv, args)
    order = torch.randperm(len(obs), device=device)  # the baseline, after the policy step: one epoch of MSE
    for k in range(max(len(obs) // args.batch_size - 1, 1)):
        idx = order[k * args.batch_size:(k + 1) * args.batch_size]
        baseline_loss = ((baseline(obs[idx], steps[idx]) - returns[idx]) ** 2).mean()
        baseline_opt.zero_grad(set_to_none=True)
        baseline_loss.backward()
        baseline_opt.step()
    return {"model_return": path_rewards.sum(1).mean(), "halted_fraction": halted.float().mean(),
            "path_length": alive.sum(1).float().mean(), "alpha": alpha, "kl": kl, "baseline_loss": baseline_loss,
            "log_std": policy.log_std.mean(), "actions_outside_bounds": (actions.abs() > 1.0).float().mean()}


def main(args: Args) -> dict:
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    set_seed(args.seed)
    device = pick_device(args.device)
    data = load_data(args, keep_unclipped_actions=True)  # the models learn the action as recorded
    resolve_config(args, data)
    scaled = scale_data(data, args, device)
    halt_reward = halt_reward_schedule(args, scaled.rewards, device)
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    model = DynamicsEnsemble(obs_dim, act_dim, args.n_models, args.model_hidden, args.learn_reward).to(device)
    policy = GaussianMLPPolicy(obs_dim, act_dim, args.policy_hidden, args.init_log_std).to(device)
    baseline = Baseline(obs_dim).to(device)
    baseline_opt = torch.optim.Adam(baseline.parameters(), lr=1e-3, weight_decay=1e-3)
    run = Run("morel", args)
    run.write_config(device, data)
    modules = {"dynamics": model, "policy": policy, "baseline": baseline, "baseline_opt": baseline_opt}
    checkpoint = run.dir / "checkpoint.pt"
    resumed = None
    if args.resume and checkpoint.exists():
        resumed = torch.load(checkpoint, weights_only=True, map_location="cpu")
    if resumed is None or "fit_progress" in resumed:  # no checkpoint, or one written during the dynamics fit
        prepare_planner(run, modules, scaled, args, device, resumed)
    save_dynamics(run, model, resumed, args)
    # the shared evaluation standardises states as (s - mean) / std: mean 0, std 1 / scale gives the scaled state
    state_space = type("StateSpace", (), {"obs_mean": torch.zeros(obs_dim, device=device),
                                          "obs_std": 1.0 / scaled.obs_scale})
    act = lambda s: policy(s).clamp(-1.0, 1.0)  # the env's action bounds, as mjrl's GymEnv clips (and the cost is on it)
    return train(args, run, device, modules, lambda step: npg_iteration(modules, scaled, halt_reward, args, device),
                 act, state_space)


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
