"""Behaviour cloning (BC): the reference row of every table.

Pomerleau 1991, "Efficient Training of Artificial Neural Networks for Autonomous Navigation";
as an offline-RL baseline see Fu et al. 2020 (D4RL), https://arxiv.org/abs/2004.07219.

Idea: ignore rewards and regress the dataset's actions on its states with a deterministic MLP. It
scores what imitating the data alone gets, so every method in this repository is read against it:
    min_theta E_{(s,a)~D} || pi_theta(s) - a ||^2      (mean over batch and action dimensions)

Defaults follow d3rlpy's BC (so the two can be compared step for step): deterministic policy MLP
256x256 with a tanh output, Adam lr 1e-3, batch 256, no state normalisation (`--normalize-states`
standardises them). `--top-fraction F` is the %BC of the Decision Transformer paper's tables: BC on
the best trajectories by return that make up F of the timesteps (the DT code's pct_traj).
Data convention: only states and actions are used (no bootstrapping); %BC splits trajectories at
terminals and timeouts. Actions recorded unclipped (the `*-unclipped` kinds, mjrl's convention) are
clipped to the action space on load.

Results: benchmark/results/bc.md.

    python algorithms/bc.py --env hopper --dataset medium
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn


@dataclass
class Args:
    lr: float = 1e-3
    """Adam learning rate"""
    hidden: int = 256
    """width of the two hidden layers"""
    normalize_states: bool = False
    """standardise states with the dataset's mean and std (d3rlpy's BC does not)"""
    top_fraction: float = 1.0
    """%BC (Decision Transformer's tables): clone only the best trajectories by return, as many as make up
    this fraction of the timesteps (1.0: all the data)"""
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
    total_steps: int = 500_000
    """gradient steps"""
    batch_size: int = 256
    """minibatch size"""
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


class Policy(nn.Module):
    """Deterministic policy pi(s) = tanh(MLP(s)), two hidden layers."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, act_dim), nn.Tanh())

    def forward(self, obs):
        return self.net(obs)


def bc_loss(policy: Policy, obs, actions):
    """L(theta) = E_{(s,a)~D} ||pi_theta(s) - a||^2 (mean over batch and action dimensions)."""
    return ((policy(obs) - actions) ** 2).mean()


def best_trajectories(data: dict, fraction: float) -> dict:
    """%BC's data: trajectories (split at terminals and timeouts; rows after the last end are left out) sorted by
    return, the best kept until they hold `fraction` of the timesteps (at least one), as the DT code's pct_traj."""
    if not 0.0 < fraction <= 1.0:
        raise SystemExit(f"error: --top-fraction {fraction} must be in (0, 1].")
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    starts = np.r_[0, ends[:-1] + 1]
    lengths = ends - starts + 1
    returns = np.add.reduceat(data["rewards"].astype(np.float64), starts)
    order = np.argsort(-returns, kind="stable")
    budget = max(int(fraction * lengths.sum()), 1)
    n_keep = max(int(np.searchsorted(np.cumsum(lengths[order]), budget, side="right")), 1)  # never past the budget
    rows = np.concatenate([np.arange(starts[i], ends[i] + 1) for i in np.sort(order[:n_keep])])
    return {k: (v[rows] if isinstance(v, np.ndarray) else v) for k, v in data.items()}


def main(args: Args) -> dict:
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    set_seed(args.seed)
    device = pick_device(args.device)
    data = load_data(args)
    if args.top_fraction < 1.0:
        data = best_trajectories(data, args.top_fraction)
    batches = Batches(data, device, args.normalize_states)
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]

    policy = Policy(obs_dim, act_dim, args.hidden).to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr, fused=True)
    run = Run("bc", args)
    run.write_config(device, data)

    def update(step: int) -> dict:
        obs, actions, *_ = batches.sample(args.batch_size)
        loss = bc_loss(policy, obs, actions)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return {"loss": loss}

    return train(args, run, device, {"policy": policy, "optimizer": optimizer}, update, policy, batches)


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
