"""Export one of our datasets as a local Minari dataset (no download, no jax needed).

    python -m datasets.minari_export datasets/data/offrl-hopper-medium-s0.hdf5 --id offrl/hopper/medium-v0

It is written under MINARI_DATASETS_PATH (default ~/.minari/datasets) and loads back with
`minari.load_dataset(id)` or any script's `--minari-id`.
"""
from __future__ import annotations

import argparse

import numpy as np

from .envs import ENVS
from .load import load_hdf5


def episodes(data: dict):
    """Split flat transitions into episodes with T+1 observations each."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    start = 0
    for end in ends:
        sl = slice(start, end + 1)
        obs = np.concatenate([data["observations"][sl], data["next_observations"][end:end + 1]])
        yield obs, data["actions"][sl], data["rewards"][sl], data["terminals"][sl], data["timeouts"][sl]
        start = end + 1


def export(path: str, dataset_id: str):
    import minari
    from minari.data_collector import EpisodeBuffer

    data = load_hdf5(path)
    if str(data["attrs"].get("actions_recorded", "as applied")) == "unclipped":
        raise SystemExit(f"error: {path} records its actions unclipped (mjrl's convention), which a Minari dataset "
                         "cannot say; export the kind without -unclipped instead.")
    env = str(data["attrs"].get("env", ""))
    if env not in ENVS:
        raise SystemExit(f"error: {path} does not record which env it is from (attribute 'env').")
    buffers = [EpisodeBuffer(id=i, observations=o, actions=a, rewards=r, terminations=t, truncations=u)
               for i, (o, a, r, t, u) in enumerate(episodes(data))]
    _, lo, hi = ENVS[env]
    return minari.create_dataset_from_buffers(
        dataset_id=dataset_id, buffer=buffers, env=ENVS[env][0], algorithm_name="SAC behaviour policy (offline-rl)",
        ref_min_score=lo, ref_max_score=hi, description=f"offline-rl built dataset {path}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file")
    p.add_argument("--id", required=True, help="Minari id, e.g. offrl/hopper/medium-v0")
    a = p.parse_args(argv)
    ds = export(a.file, a.id)
    print(f"wrote Minari dataset {a.id}: {ds.total_episodes} episodes, {ds.total_steps} steps")


if __name__ == "__main__":
    main()
