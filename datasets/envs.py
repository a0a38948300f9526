"""Environment registry: short names, gymnasium ids, D4RL reference returns."""
from __future__ import annotations

import os
from pathlib import Path

# name -> (gymnasium id, D4RL random-policy return, D4RL expert return)
ENVS: dict[str, tuple[str, float, float]] = {
    "hopper": ("Hopper-v5", -20.272305, 3234.3),
    "halfcheetah": ("HalfCheetah-v5", -280.178953, 12135.0),
    "walker2d": ("Walker2d-v5", 1.629008, 4592.3),
    "ant": ("Ant-v5", -325.6, 3879.7),
    # PointMaze (gymnasium-robotics): references measured here as Minari does (datasets/maze.py
    # `reference_returns`: 100 episodes of a uniform random policy / the waypoint controller, seed 0)
    "pointmaze-umaze": ("PointMaze_UMaze-v3", 15.03, 230.37),
    "pointmaze-medium": ("PointMaze_Medium-v3", 14.77, 465.51),
    "pointmaze-large": ("PointMaze_Large-v3", 5.84, 593.36),
}

D4RL_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")
NOISY_KINDS = ("pure", "eps-1", "eps-3", "gauss-1", "gauss-3")  # MOReL table / BRAC definitions
# the noisy kinds with the actions recorded as mjrl's sampler records them (MOReL's official pipeline): pi_p's
# Gaussian sample before any squash or clip, which the env applies clipped to the action space
UNCLIPPED_KINDS = tuple(f"{k}-unclipped" for k in NOISY_KINDS)
MAZE_KINDS = ("maze2d", "crossing")  # PointMaze only (datasets/maze.py)
KINDS = D4RL_KINDS + NOISY_KINDS + UNCLIPPED_KINDS + MAZE_KINDS

ROOT = Path(__file__).resolve().parent
POLICY_DIR = ROOT / "policies"


def data_dir() -> Path:
    """Where built datasets live: $OFFRL_DATA_DIR or datasets/data/."""
    return Path(os.environ.get("OFFRL_DATA_DIR", ROOT / "data"))


def check_env(name: str) -> str:
    if name not in ENVS:
        raise SystemExit(f"error: unknown env '{name}'. Choose one of: {', '.join(ENVS)}.")
    return ENVS[name][0]


def is_maze(name: str) -> bool:
    return name.startswith("pointmaze-")


def check_kind(kind: str, env: str | None = None) -> str:
    if kind not in KINDS:
        raise SystemExit(f"error: unknown dataset kind '{kind}'. Choose one of: {', '.join(KINDS)}.")
    if env is not None and is_maze(env) != (kind in MAZE_KINDS):
        fits = MAZE_KINDS if is_maze(env) else D4RL_KINDS + NOISY_KINDS + UNCLIPPED_KINDS
        raise SystemExit(f"error: dataset kind '{kind}' does not exist for {env}; choose one of: {', '.join(fits)}.")
    return kind


def normalized_score(env: str, ret):
    _, lo, hi = ENVS[env]
    return 100.0 * (ret - lo) / (hi - lo)


def make_env(name: str, **kwargs):
    import gymnasium as gym

    if is_maze(check_env(name)):
        from .maze import make_maze_env
        return make_maze_env(name, **kwargs)
    return gym.make(check_env(name), **kwargs)
