"""The behaviour policy as numpy: a tanh-Gaussian MLP (2x256, as D4RL's SAC policies).

Checkpoints are .npz files of float16 weights (small to ship); rollouts run in float32.
Keys: w0 b0 w1 b1 (hidden), w_mu b_mu, w_logstd b_logstd (heads).

The forward pass does not use BLAS, so a build is the same bytes on any CPU's BLAS kernel: a matrix
product through numpy's BLAS (OpenBLAS) takes its kernel, and with it the order of each sum, from the
CPU, and a rollout grows one last-bit difference in an action into different episodes. `dense` forms
every product x_i * w_ij exactly rounded in float32 and adds them in input order (i = 0, 1, ...), the
same operations on every machine; tanh and exp are taken in float64 and rounded to float32, so a
library's last-bit error in them moves a float32 result only where it lies within that error of a
rounding boundary. A 100k hopper medium build took 27.3 s against 26.5 s with the BLAS product (README).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
KEYS = ("w0", "b0", "w1", "b1", "w_mu", "b_mu", "w_logstd", "b_logstd")


class NumpyActor:
    def __init__(self, params: dict[str, np.ndarray]):
        missing = [k for k in KEYS if k not in params]
        if missing:
            raise ValueError(f"policy checkpoint lacks {missing}")
        self.p = {k: np.asarray(params[k], dtype=np.float32) for k in KEYS}
        self.obs_dim = self.p["w0"].shape[0]
        self.act_dim = self.p["w_mu"].shape[1]

    @classmethod
    def load(cls, path: str | Path) -> "NumpyActor":
        with np.load(path) as f:
            return cls({k: f[k] for k in f.files})

    def dist(self, obs: np.ndarray):
        x = obs.astype(np.float32)
        h = np.maximum(dense(x, self.p["w0"], self.p["b0"]), 0.0)
        h = np.maximum(dense(h, self.p["w1"], self.p["b1"]), 0.0)
        mu = dense(h, self.p["w_mu"], self.p["b_mu"])
        log_std = np.clip(dense(h, self.p["w_logstd"], self.p["b_logstd"]), LOG_STD_MIN, LOG_STD_MAX)
        return mu, log_std

    def act(self, obs: np.ndarray, rng: np.random.Generator | None, deterministic: bool = False, squash: bool = True):
        """a = tanh(mu + std * eps), eps ~ N(0, I); deterministic: tanh(mu). squash=False: the Gaussian's sample
        mu + std * eps itself, unbounded (read as a linear-output Gaussian policy, as mjrl's are)."""
        mu, log_std = self.dist(obs)
        if deterministic or rng is None:
            return tanh32(mu) if squash else mu
        sample = mu + exp32(log_std) * rng.standard_normal(mu.shape).astype(np.float32)
        return tanh32(sample) if squash else sample


def dense(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x @ w + b in float32 without BLAS: the products x_i * w_ij summed in input order, then + b.

    The products are laid out in C order, so the summed axis is not the innermost one in memory: numpy
    then adds one input row at a time (vector lanes run across outputs), never pairwise, and the order
    does not depend on the CPU's vector width. (With the input axis innermost, e.g. a Fortran-order w,
    numpy would sum pairwise in blocks.) tests/test_datasets.py checks it against a plain loop."""
    products = np.multiply(x[..., :, None], w, order="C")  # (..., in, out), each exactly rounded
    return np.add.reduce(products, axis=-2) + b


def tanh32(x: np.ndarray) -> np.ndarray:
    return np.tanh(x.astype(np.float64)).astype(np.float32)


def exp32(x: np.ndarray) -> np.ndarray:
    return np.exp(x.astype(np.float64)).astype(np.float32)


def save_actor(path: str | Path, params: dict[str, np.ndarray]) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{k: np.asarray(v, dtype=np.float16) for k, v in params.items()})
    tmp.replace(path)


def sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def evaluate(actor: NumpyActor, env_name: str, episodes: int = 10, seed: int = 10_000,
             deterministic: bool = False) -> np.ndarray:
    """Returns of `episodes` full episodes (stochastic actions unless deterministic)."""
    from .envs import make_env

    env = make_env(env_name)
    rng = np.random.default_rng(seed)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, total = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(actor.act(obs, rng, deterministic))
            total += r
            done = term or trunc
        returns.append(total)
    env.close()
    return np.asarray(returns)
