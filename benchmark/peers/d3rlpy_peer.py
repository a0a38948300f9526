"""Updates/s of d3rlpy 2.8.1 on one of this project's HDF5 files, for `python -m benchmark.speed`.

    PY=$(bash benchmark/peers/setup.sh | tail -1)
    $PY benchmark/peers/d3rlpy_peer.py cql 300 --data datasets/data/offrl-hopper-medium-s0.hdf5 --threads 2

It runs in the venv that setup.sh builds (d3rlpy pins gymnasium 1.0.0, so it cannot live in the
project's environment) and imports nothing from the project. It trains ALGO for N_STEPS gradient
steps the way d3rlpy's own `fit()` does, one `sample_transition_batch` then one `update` per step
(dt: one `sample_trajectory_batch` of `context_size` steps, as d3rlpy's transformer `fit()`), and
prints one line `RESULT {json}`; `benchmark/speed.py` reads `updates_per_s` from it.

Timing: the first `--untimed` steps (default 20: lazy allocations, first-call overheads) are not
counted; over the rest, `updates_per_s` is steps / wall time of sampling + update, and
`updates_per_s_update_only` leaves the sampling out. Loading the file and building the networks are
not timed either. `other_cpu_cores` is how busy the rest of the machine was meanwhile (Linux only):
on a 2-core machine a neighbour that takes a core slows torch's 2 threads many times over, so a run
where it is well above 0 says little.

`--preset paper` (the only one) is what d3rlpy's reproduction scripts (reproductions/offline/*.py at
v2.8.1) set for the D4RL locomotion tasks; every other field keeps d3rlpy's default:

    bc   : deterministic policy, MLP 256-256, batch 256, lr 1e-3
    cql  : actor and 2 critics MLP 256-256-256, batch 256, 10 sampled actions per proposal,
           fixed conservative weight 5 (alpha lr 0), actor lr 1e-4, critic lr 3e-4, temperature lr 1e-4
    bcq  : actor and 2 critics MLP 400-300, VAE 750-750, batch 100, lr 1e-3 for all three, lambda 0.75,
           perturbation 0.05, n_action_samples 100 (d3rlpy uses one count for the target and for acting)
    bear : actor and 2 critics 256-256, VAE 750-750, batch 256, MMD with sigma 20 on 4 samples
           (laplacian kernel; gaussian when the file's `env` attribute is halfcheetah or ant, as
           our bear.py's `--kernel auto`; d3rlpy's script: gaussian on halfcheetah only), 10 target
           samples, 100 acting samples, alpha threshold 0.05, entropy off (temperature lr 0,
           initial 1e-20), warm-up of 40000 steps in which the actor's loss is the MMD term alone
    dt   : the official Decision Transformer code's settings, which are also our dt.py's defaults:
           3 GPT-2 blocks, 1 head, width 128 (the state embedding is one linear layer to 128,
           `VectorEncoderFactory([128], exclude_last_activation=True)`), ReLU, dropout 0.1 on
           embeddings, attention and residuals, a learned timestep embedding (`SIMPLE`) for
           timesteps up to 1000, context 20, batch 64, AdamW lr 1e-4 with weight decay 1e-4,
           linear warm-up over 10000 steps, gradient-norm clip 0.25, rewards (and so returns-to-go)
           times 0.001, states standardised (`StandardObservationScaler`); all of it is what
           reproductions/offline/decision_transformer.py sets, ReLU and dropout being d3rlpy's defaults

`--set FIELD=VALUE` (repeatable) replaces one field of the d3rlpy config afterwards; VALUE is read as
JSON when it parses (numbers, true/false, lists), as a string otherwise. speed.py uses it to match
our scripts: `n_action_samples=10` for BCQ (our target's sample count), `warmup_steps=0` for BEAR.

How d3rlpy reads the file (so its transitions are what it can make of ours): an episode ends at a
`terminals` or `timeouts` flag; a step with both is a termination (d3rlpy 2.8.1 refuses the overlap,
later releases resolve it the same way); data after the last flag is closed as a time-limit end.
d3rlpy builds next observations from `observations[t + 1]` inside an episode, so the last step of
each time-limited episode yields no transition and `next_observations` is not read.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import h5py
import numpy as np
import torch

import d3rlpy
from d3rlpy.algos.utility import build_scalers_with_trajectory_slicer, build_scalers_with_transition_picker

ALGOS = ("bc", "cql", "bcq", "bear", "dt")
SEQUENCE_ALGOS = ("dt",)  # trained on trajectory segments, not on transitions


def read_hdf5(path: str) -> tuple[d3rlpy.dataset.MDPDataset, dict]:
    """The file as a d3rlpy MDPDataset, and a few counts that say what d3rlpy made of it."""
    with h5py.File(path, "r") as f:
        arrays = {k: f[k][:] for k in ("observations", "actions", "rewards", "terminals")}
        timeouts = f["timeouts"][:] if "timeouts" in f else np.zeros(len(arrays["terminals"]))
        env = f.attrs.get("env", "")
        if str(f.attrs.get("actions_recorded", "as applied")) == "unclipped":  # as our scripts load such files
            arrays["actions"] = np.clip(arrays["actions"], -1.0, 1.0)
    terminal = arrays["terminals"].astype(bool)
    time_limit = timeouts.astype(bool) & ~terminal
    if not (terminal[-1] or time_limit[-1]):
        time_limit[-1] = True
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"].astype(np.float32),
        actions=arrays["actions"].astype(np.float32),
        rewards=arrays["rewards"].astype(np.float32).reshape(-1, 1),
        terminals=terminal.astype(np.float32),
        timeouts=time_limit.astype(np.float32),
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    )
    counts = {"file": os.path.basename(path), "env": env.decode() if isinstance(env, bytes) else str(env),
              "steps": int(len(terminal)),
              "episodes": int((terminal | time_limit).sum()), "terminals": int(terminal.sum()),
              "transitions": int(dataset.transition_count)}
    return dataset, counts


def mlp(*units: int) -> d3rlpy.models.VectorEncoderFactory:
    return d3rlpy.models.VectorEncoderFactory(hidden_units=list(units))


def paper_config(algo: str, env: str):
    """d3rlpy's config for ALGO with the reproduction scripts' settings (see the module docstring)."""
    if algo == "bc":
        return d3rlpy.algos.BCConfig(policy_type="deterministic", encoder_factory=mlp(256, 256),
                                     batch_size=256, learning_rate=1e-3)
    if algo == "cql":
        return d3rlpy.algos.CQLConfig(
            actor_encoder_factory=mlp(256, 256, 256), critic_encoder_factory=mlp(256, 256, 256),
            batch_size=256, n_action_samples=10, conservative_weight=5.0, alpha_learning_rate=0.0,
            actor_learning_rate=1e-4, critic_learning_rate=3e-4, temp_learning_rate=1e-4)
    if algo == "bcq":
        return d3rlpy.algos.BCQConfig(
            actor_encoder_factory=mlp(400, 300), critic_encoder_factory=mlp(400, 300),
            imitator_encoder_factory=mlp(750, 750), batch_size=100, actor_learning_rate=1e-3,
            critic_learning_rate=1e-3, imitator_learning_rate=1e-3, lam=0.75, action_flexibility=0.05,
            n_action_samples=100)
    if algo == "bear":
        return d3rlpy.algos.BEARConfig(
            actor_encoder_factory=mlp(256, 256), critic_encoder_factory=mlp(256, 256),
            imitator_encoder_factory=mlp(750, 750), batch_size=256,
            mmd_kernel="gaussian" if env in ("halfcheetah", "ant") else "laplacian",
            mmd_sigma=20.0, n_mmd_action_samples=4, n_target_samples=10, n_action_samples=100,
            alpha_threshold=0.05, actor_learning_rate=1e-4, critic_learning_rate=3e-4,
            imitator_learning_rate=3e-4, alpha_learning_rate=1e-3, temp_learning_rate=0.0,
            initial_temperature=1e-20, warmup_steps=40_000)
    if algo == "dt":
        schedule = d3rlpy.optimizers.WarmupSchedulerFactory(warmup_steps=10_000)
        return d3rlpy.algos.DecisionTransformerConfig(
            num_layers=3, num_heads=1, context_size=20, max_timestep=1000, batch_size=64,
            encoder_factory=d3rlpy.models.VectorEncoderFactory(hidden_units=[128], exclude_last_activation=True),
            activation_type="relu", attn_dropout=0.1, resid_dropout=0.1, embed_dropout=0.1,
            position_encoding_type=d3rlpy.PositionEncodingType.SIMPLE, learning_rate=1e-4,
            optim_factory=d3rlpy.optimizers.AdamWFactory(weight_decay=1e-4, clip_grad_norm=0.25,
                                                         lr_scheduler_factory=schedule),
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
            reward_scaler=d3rlpy.preprocessing.MultiplyRewardScaler(0.001))
    raise SystemExit(f"error: no settings for '{algo}'; choose from {', '.join(ALGOS)}")


def with_overrides(config, assignments: list[str]):
    fields = {f.name for f in dataclasses.fields(config)}
    changes = {}
    for item in assignments:
        name, sep, text = item.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"error: --set {item!r}: expected FIELD=VALUE with FIELD a field of "
                             f"{type(config).__name__}")
        try:
            changes[name] = json.loads(text)
        except json.JSONDecodeError:
            changes[name] = text
    return dataclasses.replace(config, **changes)


def busy_ticks() -> tuple[int, int] | None:
    """(ticks the whole machine was busy, ticks this process ran), from /proc; None elsewhere."""
    try:
        with open("/proc/stat") as f:
            user, nice, system, idle, iowait, *rest = map(int, f.readline().split()[1:])
        with open("/proc/self/stat") as f:
            utime, stime = map(int, f.read().rpartition(")")[2].split()[11:13])
    except OSError:
        return None
    return user + nice + system + sum(rest), utime + stime


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("algo", choices=ALGOS)
    p.add_argument("n_steps", type=int, help="gradient steps, the untimed ones included")
    p.add_argument("--data", required=True, help="HDF5 file in D4RL layout")
    p.add_argument("--preset", choices=["paper"], default="paper")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--untimed", type=int, default=20, help="first steps left out of the timing")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=0,
                   help="accepted for the same command line as other peers; only 0 (no evaluation)")
    p.add_argument("--json", default=None, help="also append the result to this JSONL file")
    a = p.parse_args(argv)
    if a.eval_episodes:
        raise SystemExit("error: this peer measures throughput only; pass --eval-episodes 0")
    if a.n_steps <= a.untimed:
        raise SystemExit(f"error: N_STEPS must exceed --untimed ({a.untimed})")
    if a.threads:
        torch.set_num_threads(a.threads)

    d3rlpy.seed(a.seed)
    dataset, counts = read_hdf5(a.data)
    config = with_overrides(paper_config(a.algo, counts["env"]), a.overrides)
    agent = config.create(device="cpu:0")
    # what fit() does first (a no-op without scalers), then the batches it draws
    if a.algo in SEQUENCE_ALGOS:
        build_scalers_with_trajectory_slicer(agent, dataset)
        sample = lambda: dataset.sample_trajectory_batch(config.batch_size, length=config.context_size)
    else:
        build_scalers_with_transition_picker(agent, dataset)
        sample = lambda: dataset.sample_transition_batch(config.batch_size)
    agent.build_with_dataset(dataset)

    update_s = 0.0
    losses: dict = {}
    for step in range(a.n_steps):
        if step == a.untimed:
            update_s, start, ticks0 = 0.0, time.perf_counter(), busy_ticks()
        batch = sample()
        t = time.perf_counter()
        losses = agent.update(batch)
        update_s += time.perf_counter() - t
    wall_s = time.perf_counter() - start
    ticks1 = busy_ticks()
    timed = a.n_steps - a.untimed

    result = {"algo": a.algo, "preset": a.preset, "overrides": a.overrides, "n_steps": a.n_steps,
              "timed_steps": timed, "batch_size": config.batch_size,
              "context_size": getattr(config, "context_size", None), "threads": torch.get_num_threads(),
              "updates_per_s": round(timed / wall_s, 2),
              "updates_per_s_update_only": round(timed / update_s, 2), "timed_s": round(wall_s, 3),
              "other_cpu_cores": None, "d3rlpy": d3rlpy.__version__, "torch": torch.__version__,
              "losses": {k: round(float(v), 5) for k, v in losses.items()}, "dataset": counts}
    if ticks0 and ticks1:
        others = (ticks1[0] - ticks0[0]) - (ticks1[1] - ticks0[1])
        result["other_cpu_cores"] = round(max(others, 0) / os.sysconf("SC_CLK_TCK") / wall_s, 2)
    print("RESULT " + json.dumps(result), flush=True)
    if a.json:
        with open(a.json, "a") as f:
            f.write(json.dumps(result) + "\n")
    return result


if __name__ == "__main__":
    main()
