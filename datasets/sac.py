"""Soft Actor-Critic (Haarnoja et al. 2018) to train the behaviour policies of the datasets.

D4RL's locomotion policies came from SAC with a 2x256 tanh-Gaussian actor; this trainer uses the
same actor, twin 2x256 critics (one batched module), automatic entropy tuning (target -|A|),
lr 3e-4, batch 256, gamma 0.99, tau 5e-3, one update per env step after `start_steps` uniform
random steps.

Every `snapshot_every` env steps the actor is written as a float16 .npz (what the dataset builder
rolls out) and evaluated over 10 stochastic episodes; `log.jsonl` records each snapshot's return.
The whole state (networks, optimisers, replay buffer, RNGs) is checkpointed so an interrupted
run resumes where it stopped (the episode in progress is dropped):

    python -m datasets.sac --env hopper --total-steps 1000000 --threads 1
    # run again with the same --workdir to resume
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .envs import ENVS, make_env, normalized_score
from .policy import LOG_STD_MAX, LOG_STD_MIN, NumpyActor, evaluate, save_actor


class EnsembleLinear(nn.Module):
    """`n` independent linear layers applied in one batched matmul: x (n, B, in) -> (n, B, out)."""

    def __init__(self, n: int, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out))
        self.bias = nn.Parameter(torch.empty(n, 1, d_out))
        bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default init
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class TwinQ(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(EnsembleLinear(2, obs_dim + act_dim, hidden), nn.ReLU(),
                                 EnsembleLinear(2, hidden, hidden), nn.ReLU(),
                                 EnsembleLinear(2, hidden, 1))

    def forward(self, obs, act):  # -> (2, B)
        x = torch.cat([obs, act], -1).unsqueeze(0).expand(2, -1, -1)
        return self.net(x).squeeze(-1)


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)

    def forward(self, obs):
        """Reparameterised tanh-Gaussian sample and its log-density (with the tanh correction)."""
        h = self.trunk(obs)
        mu, log_std = self.mu(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        u = mu + log_std.exp() * torch.randn_like(mu)
        # log N(u; mu, std) - sum log(1 - tanh(u)^2), the latter in the stable softplus form
        log_prob = (-0.5 * ((u - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob

    def numpy_params(self) -> dict[str, np.ndarray]:
        t = lambda p: p.detach().cpu().numpy()
        return {"w0": t(self.trunk[0].weight).T, "b0": t(self.trunk[0].bias),
                "w1": t(self.trunk[2].weight).T, "b1": t(self.trunk[2].bias),
                "w_mu": t(self.mu.weight).T, "b_mu": t(self.mu.bias),
                "w_logstd": t(self.log_std.weight).T, "b_logstd": t(self.log_std.bias)}


def atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, choices=list(ENVS))
    p.add_argument("--total-steps", type=int, default=1_000_000)
    p.add_argument("--start-steps", type=int, default=5_000, help="uniform random actions before learning")
    p.add_argument("--snapshot-every", type=int, default=10_000)
    p.add_argument("--checkpoint-every", type=int, default=20_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workdir", default=None, help="default datasets/sac_runs/<env>_s<seed>")
    a = p.parse_args(argv)

    torch.set_num_threads(a.threads)
    work = Path(a.workdir or Path(__file__).parent / "sac_runs" / f"{a.env}_s{a.seed}")
    (work / "snapshots").mkdir(parents=True, exist_ok=True)
    env = make_env(a.env)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    gamma, tau, batch, lr = 0.99, 5e-3, 256, 3e-4

    torch.manual_seed(a.seed)
    actor, q = Actor(obs_dim, act_dim), TwinQ(obs_dim, act_dim)
    q_target = TwinQ(obs_dim, act_dim)
    q_target.load_state_dict(q.state_dict())
    q_target.requires_grad_(False)
    log_alpha = torch.zeros((), requires_grad=True)
    target_entropy = -float(act_dim)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=lr, fused=True)
    q_opt = torch.optim.Adam(q.parameters(), lr=lr, fused=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=lr, fused=True)

    cap = a.total_steps
    buf = {"obs": torch.zeros(cap, obs_dim), "act": torch.zeros(cap, act_dim), "rew": torch.zeros(cap),
           "next_obs": torch.zeros(cap, obs_dim), "term": torch.zeros(cap)}
    view = {k: v.numpy() for k, v in buf.items()}  # numpy views share the tensors' memory
    rng = np.random.default_rng(a.seed)
    step, ep_ret, ep_len, ep_count = 0, 0.0, 0, 0
    obs, _ = env.reset(seed=a.seed)

    ckpt = work / "checkpoint.pt"
    if ckpt.exists():
        s = torch.load(ckpt, weights_only=False)
        for m, k in ((actor, "actor"), (q, "q"), (q_target, "q_target"), (actor_opt, "actor_opt"),
                     (q_opt, "q_opt"), (alpha_opt, "alpha_opt")):
            m.load_state_dict(s[k])
        with torch.no_grad():
            log_alpha.copy_(s["log_alpha"])
        step, ep_ret, ep_len, ep_count = s["step"], s["ep_ret"], s["ep_len"], s["ep_count"]
        with np.load(work / "buffer.npz") as f:
            for k in view:
                view[k][:step] = f[k][:step]
        rng.bit_generator.state = s["np_rng"]
        torch.set_rng_state(s["torch_rng"])
        # the episode in progress at the checkpoint is dropped: a fresh one starts
        ep_ret, ep_len = 0.0, 0
        obs, _ = env.reset(seed=a.seed + 1 + ep_count)
        print(f"resumed from step {step}", flush=True)
    else:
        (work / "config.json").write_text(json.dumps(vars(a) | {"gamma": gamma, "tau": tau, "batch": batch, "lr": lr}, indent=1))
        save_actor(work / "snapshots" / f"actor_{0:07d}.npz", actor.numpy_params())

    log = open(work / "log.jsonl", "a")
    t0, t_step0 = time.time(), step

    def update():
        idx = torch.randint(0, step, (batch,))
        o, ac, r, o2, d = (buf[k][idx] for k in ("obs", "act", "rew", "next_obs", "term"))
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = actor(o2)
            target = r + gamma * (1 - d) * (q_target(o2, a2).min(0).values - alpha * logp2)
        q_loss = F.mse_loss(q(o, ac), target.expand(2, -1), reduction="none").mean(1).sum()
        q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        q_opt.step()

        a_pi, logp = actor(o)
        q.requires_grad_(False)
        actor_loss = (alpha * logp - q(o, a_pi).min(0).values).mean()
        q.requires_grad_(True)
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_opt.step()

        alpha_loss = -(log_alpha * (logp.detach() + target_entropy)).mean()
        alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        alpha_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(q_target.parameters()), list(q.parameters()), tau)
        return q_loss, actor_loss

    recent = []
    while step < a.total_steps:
        if step < a.start_steps:
            act = rng.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                act = actor(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0][0].numpy()
        next_obs, r, term, trunc, _ = env.step(act)
        view["obs"][step], view["act"][step], view["rew"][step] = obs, act, r
        view["next_obs"][step], view["term"][step] = next_obs, float(term)
        step += 1
        ep_ret += r
        ep_len += 1
        obs = next_obs
        if term or trunc:
            recent = (recent + [ep_ret])[-10:]
            ep_count += 1
            obs, _ = env.reset(seed=a.seed + 1 + ep_count)
            ep_ret, ep_len = 0.0, 0
        if step >= a.start_steps:
            q_loss, actor_loss = update()

        if step % a.snapshot_every == 0:
            snap = work / "snapshots" / f"actor_{step:07d}.npz"
            save_actor(snap, actor.numpy_params())
            rets = evaluate(NumpyActor.load(snap), a.env, a.eval_episodes)
            sps = (step - t_step0) / (time.time() - t0)
            rec = {"step": step, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
                   "normalized": float(normalized_score(a.env, rets.mean())), "episodes": len(rets),
                   "train_return_last10": float(np.mean(recent)) if recent else None,
                   "alpha": float(log_alpha.exp()), "env_steps_per_s": sps, "time": time.time()}
            if step > a.start_steps:
                rec |= {"q_loss": float(q_loss), "actor_loss": float(actor_loss)}
            log.write(json.dumps(rec) + "\n")
            log.flush()
            print(f"step {step:>8d}  eval {rets.mean():8.1f} ± {rets.std():6.1f}  (norm {rec['normalized']:.1f})"
                  f"  {sps:.0f} steps/s", flush=True)
        if step % a.checkpoint_every == 0 or step == a.total_steps:
            tmp = work / "buffer.tmp.npz"
            np.savez(tmp, **{k: v[:step] for k, v in view.items()})
            tmp.replace(work / "buffer.npz")
            atomic_torch_save({"actor": actor.state_dict(), "q": q.state_dict(), "q_target": q_target.state_dict(),
                               "actor_opt": actor_opt.state_dict(), "q_opt": q_opt.state_dict(),
                               "alpha_opt": alpha_opt.state_dict(), "log_alpha": log_alpha.detach().clone(),
                               "step": step, "ep_ret": ep_ret, "ep_len": ep_len, "ep_count": ep_count,
                               "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                               }, ckpt)
    print("done", flush=True)


if __name__ == "__main__":
    main()
