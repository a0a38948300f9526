"""Dataset builder, loaders and bad-input handling."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from tests.conftest import TINY, run_cli
from datasets.build import build, cut_last_episode, episode_returns
from datasets.envs import KINDS, POLICY_DIR
from datasets.load import DataError, load_hdf5, load_minari
from datasets.policy import sha256

KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_builds_with_d4rl_layout(tiny_dataset, kind):
    env, env_id, obs_dim, act_dim = {"maze2d": ("pointmaze-umaze", "PointMaze_UMaze-v3", 6, 2),
                                     "crossing": ("pointmaze-medium", "PointMaze_Medium-v3", 6, 2)}.get(
        kind, ("hopper", "Hopper-v5", 11, 3))
    path = tiny_dataset(env, kind)
    with h5py.File(path) as f:
        assert set(KEYS) <= set(f.keys())
        n = len(f["rewards"])
        assert f["observations"].shape == (n, obs_dim) and f["actions"].shape == (n, act_dim)
        assert f["next_observations"].shape == (n, obs_dim)
        for k in ("observations", "actions", "rewards", "next_observations"):
            assert f[k].dtype == np.float32
        assert f["terminals"].dtype == bool and f["timeouts"].dtype == bool
        attrs = dict(f.attrs)
        term, tout = f["terminals"][()], f["timeouts"][()]
        obs, nobs = f["observations"][()], f["next_observations"][()]
    for key in ("env", "env_id", "dataset", "seed", "behaviour_policy", "n_transitions", "behaviour_return_mean",
                "behaviour_normalized_score", "builder_version", "built_with_numpy", "built_with_mujoco",
                "built_with_cpu", "built_with_blas"):
        assert key in attrs, key
    assert attrs["dataset"] == kind and attrs["env_id"] == env_id and attrs["n_transitions"] == n
    assert attrs["built_with_numpy"] == np.__version__
    assert not (term & tout).any(), "a step is either a termination or a time-limit end"
    assert term[-1] or tout[-1], "the data ends on an episode boundary"
    # inside an episode s' is the next step's s; across a boundary it is not
    inside = ~(term | tout)[:-1]
    np.testing.assert_array_equal(nobs[:-1][inside], obs[1:][inside])
    if kind.endswith("-unclipped"):  # mjrl's convention: pi_p's Gaussian sample, recorded before the env clips it
        assert attrs["actions_recorded"] == "unclipped" and np.abs(f_actions(path)).max() > 1.0
    else:
        assert "actions_recorded" not in attrs and np.abs(f_actions(path)).max() <= 1.0
    if kind not in ("medium-replay", "medium-expert", "crossing"):  # crossing: whole episodes, about TINY
        assert n == TINY
    if kind.removesuffix("-unclipped") in ("eps-1", "eps-3", "gauss-1", "gauss-3"):
        assert attrs["eps"] + attrs["gauss_std"] > 0


def f_actions(path):
    with h5py.File(path) as f:
        return f["actions"][()]


def test_hopper_terminates_and_times_out_like_d4rl(tiny_dataset):
    """Random hopper episodes fall over (true terminals); a 1000-step episode ends in a timeout."""
    path = tiny_dataset("hopper", "random")
    d = load_hdf5(path)
    assert d["terminals"].sum() > 10
    # halfcheetah never terminates: only time-limit ends, every 1000 steps
    d = load_hdf5(tiny_dataset("halfcheetah", "random"))
    assert d["terminals"].sum() == 0
    assert np.flatnonzero(d["timeouts"]).tolist() == [999, 1999]


def test_same_seed_same_bytes_other_seed_other_data(tiny_dataset, tmp_path):
    a = build("hopper", "medium", 500, 3, tmp_path / "a.hdf5", quiet=True)
    b = build("hopper", "medium", 500, 3, tmp_path / "b.hdf5", quiet=True)
    c = build("hopper", "medium", 500, 4, tmp_path / "c.hdf5", quiet=True)
    assert a.read_bytes() == b.read_bytes()
    assert not np.array_equal(load_hdf5(a)["actions"], load_hdf5(c)["actions"])


def test_medium_expert_is_medium_cut_then_expert(tiny_dataset):
    me = load_hdf5(tiny_dataset("hopper", "medium-expert"))
    medium = load_hdf5(tiny_dataset("hopper", "medium"))
    cut = cut_last_episode(medium)
    m = len(cut["rewards"])
    assert m < TINY and len(me["rewards"]) == m + TINY
    np.testing.assert_array_equal(me["observations"][:m], cut["observations"])
    assert me["terminals"][m - 1] or me["timeouts"][m - 1]


def test_medium_replay_records_how_it_was_made(tiny_dataset):
    path = tiny_dataset("hopper", "medium-replay")
    with h5py.File(path) as f:
        assert "rebuilt" in f.attrs["replay_rebuilt"]
        assert len(f.attrs["behaviour_policy"].split(";")) >= 1


def test_episode_returns_and_cut():
    d = {"rewards": np.array([1, 1, 1, 2, 2, 5], np.float32), "terminals": np.array([0, 0, 1, 0, 1, 0], bool),
         "timeouts": np.array([0, 0, 0, 0, 0, 1], bool)}
    np.testing.assert_allclose(episode_returns(d), [3, 4, 5])
    np.testing.assert_allclose(episode_returns(cut_last_episode(d)), [3, 4])


def test_manifest_lists_every_shipped_policy_with_returns():
    man = json.loads((POLICY_DIR / "manifest.json").read_text())
    listed = set()
    for env, roles in man["envs"].items():
        for role, rec in roles.items():
            recs = rec["snapshots"] if role == "replay" else [rec]
            for r in recs:
                assert sha256(POLICY_DIR / r["file"]) == r["sha256"], r["file"]
                listed.add(r["file"])
            if role != "replay":
                assert rec["episodes"] >= 10 and "return_mean" in rec and "normalized_score" in rec
    shipped = {f"{p.parent.name}/{p.name}" for p in POLICY_DIR.glob("*/*.npz")}
    assert shipped == listed


def test_d4rl_file_without_next_observations_uses_qlearning_convention(tmp_path):
    """Original D4RL files: s' = s[i+1], the last step of a timeout-closed episode is dropped."""
    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    with h5py.File(tmp_path / "d4rl.hdf5", "w") as f:
        f["observations"] = obs
        f["actions"] = np.zeros((6, 1), np.float32)
        f["rewards"] = np.arange(6, dtype=np.float32)
        f["terminals"] = np.array([0, 1, 0, 0, 0, 0], bool)
        f["timeouts"] = np.array([0, 0, 0, 1, 0, 0], bool)
    d = load_hdf5(tmp_path / "d4rl.hdf5")
    # kept: 0, 1 (terminal), 2, 4; dropped: 3 (timeout) and 5 (no successor)
    np.testing.assert_array_equal(d["rewards"], [0, 1, 2, 4])
    np.testing.assert_array_equal(d["next_observations"], obs[[1, 2, 3, 5]])
    np.testing.assert_array_equal(d["terminals"], [False, True, False, False])
    # the episode 2..3 closed by a timeout ends at the last kept row, 2: boundaries survive the drop
    np.testing.assert_array_equal(d["timeouts"], [False, False, True, False])


def test_d4rl_layout_keeps_every_timeout_boundary_and_episode_returns(tmp_path):
    """A hand-made file in D4RL's layout (no next_observations): three episodes of 4 steps closed by timeouts,
    one closed by a terminal; each timeout-closed episode keeps 3 rows and its end flag."""
    n = 16
    timeouts, terminals = np.zeros(n, bool), np.zeros(n, bool)
    timeouts[[3, 7, 15]] = True
    terminals[11] = True
    with h5py.File(tmp_path / "d4rl.hdf5", "w") as f:
        f["observations"] = np.arange(2 * n, dtype=np.float32).reshape(n, 2)
        f["actions"] = np.zeros((n, 1), np.float32)
        f["rewards"] = np.ones(n, np.float32)
        f["terminals"], f["timeouts"] = terminals, timeouts
    d = load_hdf5(tmp_path / "d4rl.hdf5")
    assert len(d["rewards"]) == 13  # 16 rows less the three timeout steps
    ends = np.flatnonzero(d["terminals"] | d["timeouts"])
    np.testing.assert_array_equal(ends, [2, 5, 9, 12])
    np.testing.assert_array_equal(np.diff(np.r_[-1, ends]), [3, 3, 4, 3])  # episode lengths in rows
    assert not (d["terminals"] & d["timeouts"]).any()


def test_minari_round_trip(tiny_dataset, tmp_path, monkeypatch):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    from datasets.minari_export import export

    path = tiny_dataset("hopper", "medium")
    export(str(path), "offrl/hopper/tiny-v0")
    back, orig = load_minari("offrl/hopper/tiny-v0"), load_hdf5(path)
    for k in KEYS:
        np.testing.assert_array_equal(back[k], orig[k], err_msg=k)


def test_minari_dataset_names_its_env(tiny_dataset, tmp_path, monkeypatch):
    """Without --env a Minari dataset runs in its recorded env; a contradicting --env is one clear error."""
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    from datasets.minari_export import export

    export(str(tiny_dataset("hopper", "medium")), "offrl/hopper/tiny-v0")
    env = {"MINARI_DATASETS_PATH": str(tmp_path / "minari")}
    common = ["algorithms/bc.py", "--minari-id", "offrl/hopper/tiny-v0", "--total-steps", "2", "--eval-episodes", "0",
              "--threads", "1", "--run-dir", str(tmp_path / "runs")]
    run_cli(common, env=env)
    (d,) = (tmp_path / "runs").glob("bc__*")
    assert d.name.startswith("bc__hopper-offrl_hopper_tiny-v0__")
    p = run_cli([*common, "--env", "walker2d"], env=env, check=False)
    assert p.returncode != 0 and "was collected in Hopper-v5" in p.stderr and "--env hopper" in p.stderr


def test_info_cli(tiny_dataset):
    out = run_cli(["-m", "datasets.info", str(tiny_dataset("hopper", "medium"))]).stdout
    assert "transitions 2,000" in out and "behaviour_normalized_score" in out
    rows = run_cli(["-m", "datasets.info", "--table", str(tiny_dataset("hopper", "medium")),
                    str(tiny_dataset("hopper", "eps-3"))]).stdout.strip().splitlines()
    assert len(rows) == 4 and rows[2].startswith("| hopper | medium | 2,000 |") and rows[2].endswith("|  |")
    with h5py.File(tiny_dataset("hopper", "eps-3")) as f:
        parts = json.loads(f.attrs["returns_by_part"])
    assert rows[3].endswith(" / ".join(f"{p['return_mean']:.1f}" for p in parts.values()) + " |")


def test_episodes_at_least_counts_complete_episodes():
    """Time limit 3: episodes of 3 rows (timeout), 2 (terminal), 4 (timeout) scoring 60, 40 and 55 (normalized) and
    a 2-row cut (a timeout before the limit) scoring 90: the cut is left out, and 2 of the 3 complete episodes
    (7 of their 9 transitions) score 50 or more."""
    from datasets.envs import ENVS
    from datasets.info import episodes_at_least

    _, lo, hi = ENVS["hopper"]
    lengths, scores = [3, 2, 4, 2], [60.0, 40.0, 55.0, 90.0]
    rewards = np.concatenate([np.full(n, (lo + s / 100 * (hi - lo)) / n) for n, s in zip(lengths, scores)])
    ends = np.cumsum(lengths) - 1
    terminals, timeouts = np.zeros(len(rewards), bool), np.zeros(len(rewards), bool)
    terminals[ends[1]] = True
    timeouts[ends[[0, 2, 3]]] = True
    data = {"rewards": rewards.astype(np.float32), "terminals": terminals, "timeouts": timeouts, "attrs": {}}
    e = episodes_at_least(data, "hopper", 50, max_episode_steps=3)
    assert (e["episodes"], e["at_least"], e["transitions"], e["transitions_at_least"]) == (3, 2, 9, 7)
    assert e["best"] == pytest.approx(60.0, abs=1e-3)
    assert episodes_at_least(data, "hopper", 0, max_episode_steps=3)["at_least"] == 3
    assert episodes_at_least(data, "hopper", e["best"], max_episode_steps=3)["at_least"] == 1  # "at least": >=
    # an original D4RL file's full-length episodes hold one row less: with a limit of 4 they still count
    assert episodes_at_least({**data, "attrs": {"timeout_step_dropped": True}}, "hopper", 0, 4)["episodes"] == 3
    assert episodes_at_least(data, "hopper", 0, 4)["episodes"] == 2  # only the terminal one and the 4-row one
    with pytest.raises(SystemExit, match="no complete episode"):
        episodes_at_least({**data, "terminals": terminals & False}, "hopper", 0, 7)  # rows 3-8 merge: 6 < 7


def test_info_at_least_cli(tiny_dataset, tmp_path):
    f = str(tiny_dataset("hopper", "medium"))
    line = run_cli(["-m", "datasets.info", f, "--at-least", "0"]).stdout.strip().splitlines()[-1]
    assert line.startswith("  complete episodes scoring >= 0 (normalized): ") and "(100.0%)" in line
    p = run_cli(["-m", "datasets.info", f, "--at-least", "50", "--env", "nope"], check=False)
    assert p.returncode != 0 and "unknown env 'nope'. Choose one of: hopper" in p.stderr
    with h5py.File(tmp_path / "d4rl.hdf5", "w") as h:  # D4RL's layout names no env: --at-least asks for --env
        h["observations"], h["actions"] = np.zeros((6, 2), np.float32), np.zeros((6, 1), np.float32)
        h["rewards"], h["terminals"] = np.ones(6, np.float32), np.array([0, 1, 0, 1, 0, 0], bool)
        h["timeouts"] = np.zeros(6, bool)  # loaded: rows 0-4 (5 has no successor); 4 is the cut episode
    p = run_cli(["-m", "datasets.info", str(tmp_path / "d4rl.hdf5"), "--at-least", "50"], check=False)
    assert p.returncode != 0 and "no 'env' attribute" in p.stderr and "Pass --env, one of: hopper" in p.stderr
    out = run_cli(["-m", "datasets.info", str(tmp_path / "d4rl.hdf5"), "--at-least", "0", "--env", "hopper"]).stdout
    assert "scoring >= 0 (normalized): 2 of 2, holding 4 of their 4 transitions (100.0%)" in out


# ---- bad input: one clear message each ----

def test_truncated_file_is_reported(tiny_dataset, tmp_path):
    raw = tiny_dataset("hopper", "medium").read_bytes()
    (tmp_path / "cut.hdf5").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match="truncated or corrupt"):
        load_hdf5(tmp_path / "cut.hdf5")
    (tmp_path / "junk.hdf5").write_bytes(b"not an hdf5 file" * 100)
    with pytest.raises(DataError, match="truncated or corrupt"):
        load_hdf5(tmp_path / "junk.hdf5")


def test_missing_keys_are_reported(tmp_path):
    with h5py.File(tmp_path / "x.hdf5", "w") as f:
        f["observations"] = np.zeros((3, 11), np.float32)
    with pytest.raises(DataError, match="lacks the D4RL keys"):
        load_hdf5(tmp_path / "x.hdf5")


def test_unknown_env_or_kind_in_builder():
    p = run_cli(["-m", "datasets.build", "--env", "pong", "--dataset", "medium"], check=False)
    assert p.returncode != 0 and "unknown env 'pong'" in p.stderr
    p = run_cli(["-m", "datasets.build", "--env", "hopper", "--dataset", "mediocre"], check=False)
    assert p.returncode != 0 and "unknown dataset kind 'mediocre'" in p.stderr


def test_builder_prints_path_last(tmp_path):
    out = tmp_path / "x.hdf5"
    p = run_cli(["-m", "datasets.build", "--env", "hopper", "--dataset", "random", "--size", "50", "--out", str(out),
                 "--quiet"])
    assert p.stdout.strip().splitlines()[-1] == str(out) and out.exists()
    assert not list(tmp_path.glob("*.tmp")), "no half-written file is left behind"


def test_noisy_kinds_are_bracs_mixture(tiny_dataset, tmp_path):
    """BRAC's dcfg_eps*/dcfg_gaussian* configs: 20% uniform random, 40% pi_p, 40% noisy pi_p, in that
    order, each part ending on an episode boundary; gauss noise is clipped 1e-3 inside the bounds."""
    with h5py.File(tiny_dataset("hopper", "gauss-3")) as f:
        attrs, actions = dict(f.attrs), f["actions"][()]
        ends = f["terminals"][()] | f["timeouts"][()]
    parts = json.loads(attrs["returns_by_part"])
    assert list(parts) == ["uniform random", "pi_p", "noisy pi_p"] and attrs["noisy_mix"] == "brac"
    assert [p["transitions"] for p in parts.values()] == [TINY // 5, 2 * TINY // 5, 2 * TINY // 5]
    assert ends[TINY // 5 - 1] and ends[3 * TINY // 5 - 1], "a policy switch closes the episode"
    assert parts["uniform random"]["return_mean"] < parts["pi_p"]["return_mean"]
    assert np.abs(actions[3 * TINY // 5:]).max() <= 1 - 1e-3 + 1e-7
    # pure is pi_p alone; --noisy-mix none gives the noisy policy alone, in a file tagged -nomix
    with h5py.File(tiny_dataset("hopper", "pure")) as f:
        assert list(json.loads(f.attrs["returns_by_part"])) == ["noisy pi_p"]
    p = run_cli(["-m", "datasets.build", "--env", "hopper", "--dataset", "eps-3", "--size", "300", "--noisy-mix",
                 "none", "--quiet"], env={"OFFRL_DATA_DIR": str(tmp_path)})
    path = p.stdout.strip().splitlines()[-1]
    assert path.endswith("offrl-hopper-eps-3-n300-nomix-s0.hdf5")
    with h5py.File(path) as f:
        assert f.attrs["noisy_mix"] == "none" and list(json.loads(f.attrs["returns_by_part"])) == ["noisy pi_p"]


def test_unclipped_kinds_record_the_sample_and_step_the_env_with_it_clipped(tiny_dataset):
    """pure-unclipped draws what pure draws (same seed, same rng stream up to the first fall): pure's action is
    tanh of the recorded one; the env's next state follows from the recorded action clipped to [-1, 1]. The
    gauss noise is added unclipped, and the mixture keeps BRAC's parts."""
    from datasets.envs import make_env
    from datasets.policy import tanh32

    applied, unclipped = load_hdf5(tiny_dataset("hopper", "pure")), load_hdf5(tiny_dataset("hopper", "pure-unclipped"))
    np.testing.assert_array_equal(applied["observations"][0], unclipped["observations"][0])
    np.testing.assert_array_equal(applied["actions"][0], tanh32(unclipped["actions"][0]))
    outside = np.abs(unclipped["actions"]) > 1
    assert 0.05 < outside.mean() < 0.6, outside.mean()  # pi_p's pre-tanh sample leaves [-1, 1] often
    env = make_env("hopper")
    obs, _ = env.reset(seed=0)
    for t in range(20):  # the reward's control cost is on the applied action (MuJoCo clamps the motors either way)
        np.testing.assert_array_equal(obs.astype(np.float32), unclipped["observations"][t])
        obs, reward, *_ = env.step(np.clip(unclipped["actions"][t], -1.0, 1.0))
        np.testing.assert_array_equal(obs.astype(np.float32), unclipped["next_observations"][t])
        assert np.float32(reward) == unclipped["rewards"][t]
    with h5py.File(tiny_dataset("hopper", "gauss-3-unclipped")) as f:
        parts, actions = json.loads(f.attrs["returns_by_part"]), f["actions"][()]
    assert list(parts) == ["uniform random", "pi_p", "noisy pi_p"]
    noisy = actions[3 * TINY // 5:]  # the noisy part: pi_p's sample plus N(0, 0.3^2), neither clipped
    assert np.abs(actions[:TINY // 5]).max() <= 1.0 and (np.abs(noisy) > 1.0 + 1e-3).mean() > 0.05


def test_scripts_clip_unclipped_actions_on_load_and_morel_keeps_them(tiny_dataset):
    from tests.conftest import load_script

    path = str(tiny_dataset("hopper", "eps-1-unclipped"))
    recorded = load_hdf5(path)["actions"]
    assert np.abs(recorded).max() > 1.0
    bc, morel = load_script("bc"), load_script("morel")
    clipped = bc.load_data(bc.Args(dataset_path=path))
    np.testing.assert_array_equal(clipped["actions"], np.clip(recorded, -1.0, 1.0))
    assert clipped["attrs"]["actions_clipped_on_load"]
    assert bc.dataset_kind(bc.Args(dataset_path=path), clipped) == "eps-1"  # per-task settings follow eps-1
    kept = morel.load_data(morel.Args(dataset_path=path), keep_unclipped_actions=True)
    np.testing.assert_array_equal(kept["actions"], recorded)
    assert "load_data(args, keep_unclipped_actions=True)" in open(morel.__file__).read()


def test_stale_files_are_told_apart(tiny_dataset, tmp_path):
    from datasets.build import stale_reason

    path = tmp_path / "eps.hdf5"
    path.write_bytes(tiny_dataset("hopper", "eps-1").read_bytes())
    assert stale_reason(path, "hopper", "eps-1") is None
    assert "holds hopper-eps-1" in stale_reason(path, "hopper", "eps-3")
    assert "noisy mix is 'brac'" in stale_reason(path, "hopper", "eps-1", noisy_mix="none")
    with h5py.File(path, "a") as f:
        f.attrs["recipe_version"] = 1  # the single-policy eps-1 of builder version 1
    assert "built by recipe 1 of 'eps-1'; the builder is at 3" in stale_reason(path, "hopper", "eps-1")
    medium = tmp_path / "medium.hdf5"
    medium.write_bytes(tiny_dataset("hopper", "medium").read_bytes())
    assert stale_reason(medium, "hopper", "medium") is None
    with h5py.File(medium, "a") as f:
        f.attrs["behaviour_policy"] = "hopper/actor_0040000.npz:" + "0" * 64
    assert "manifest now ships" in stale_reason(medium, "hopper", "medium")
    replay = tiny_dataset("hopper", "medium-replay")
    assert stale_reason(replay, "hopper", "medium-replay") is None
    (tmp_path / "bad.hdf5").write_bytes(b"not hdf5")
    assert "not a readable HDF5 file" in stale_reason(tmp_path / "bad.hdf5", "hopper", "medium")
    p = run_cli(["-m", "datasets.build", "--env", "hopper", "--dataset", "medium", "--check", str(medium)], check=False)
    assert p.returncode == 3 and p.stdout.startswith("stale:")


def test_policy_forward_adds_its_products_in_input_order():
    from datasets.policy import NumpyActor, dense

    actor = NumpyActor.load(POLICY_DIR / "hopper" / "actor_0100000.npz")  # hopper's medium policy
    rng = np.random.default_rng(0)
    for key in ("w0", "w1", "w_mu"):
        w, b = actor.p[key], actor.p["b" + key[1:]]
        for shape in [(w.shape[0],), (3, w.shape[0])]:
            x = rng.standard_normal(shape).astype(np.float32)
            expected = np.zeros(shape[:-1] + (w.shape[1],), np.float32)
            for i in range(w.shape[0]):  # the order the docstring promises, one float32 rounding per step
                expected = expected + x[..., i:i + 1] * w[i]
            expected = expected + b
            for layout in (w, np.asfortranarray(w)):  # a Fortran-order w would make numpy sum pairwise
                assert np.array_equal(dense(x, layout, b), expected)
            np.testing.assert_allclose(dense(x, w, b), x @ w + b, rtol=1e-4, atol=1e-5)


@pytest.mark.skipif(__import__("platform").machine() not in ("x86_64", "AMD64"), reason="OpenBLAS x86 kernel names")
def test_built_actions_do_not_depend_on_the_blas_kernel(tmp_path):
    """With the BLAS product, forcing another OpenBLAS kernel changed hopper-medium's actions within 2000
    steps (by up to 0.06 on an AMD EPYC); the builder's forward pass uses no BLAS."""
    actions = {}
    for kernel in ("", "Nehalem", "Sandybridge"):
        out = tmp_path / f"medium-{kernel or 'default'}.hdf5"
        run_cli(["-m", "datasets.build", "--env", "hopper", "--dataset", "medium", "--size", "2000", "--quiet",
                 "--out", str(out)], env={"OPENBLAS_CORETYPE": kernel} if kernel else None)
        with h5py.File(out) as f:
            actions[kernel] = f["actions"][()]
            assert not kernel or f"OPENBLAS_CORETYPE={kernel}" in f.attrs["built_with_kernel_overrides"]
    assert np.array_equal(actions[""], actions["Nehalem"]) and np.array_equal(actions[""], actions["Sandybridge"])


def test_expert_is_the_best_fresh_evaluation_of_the_top_logged_snapshots():
    from datasets.ship import pick_expert

    log = [{"step": s, "normalized": n, "return_mean": 10 * n} for s, n in
           [(10, 50.0), (20, 90.0), (30, 80.0), (40, 85.0), (50, 20.0)]]
    fresh = {20: 60.0, 30: 82.0, 40: 79.0}  # step 20's logged 90 was luck
    seen = []

    def score(step):
        seen.append(step)
        return np.full(30, fresh[step])

    rec, rets = pick_expert(log, score, candidates=3)
    assert sorted(seen) == [20, 30, 40] and rec["step"] == 30 and rets.mean() == 82.0


def test_policy_curves_plot(tmp_path):
    from datasets.info import plot_policies

    out = tmp_path / "curves.png"
    plot_policies(str(out))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(tmp_path.glob("*.tmp*"))


def test_missing_behaviour_policy_is_one_clear_error(monkeypatch, tmp_path):
    import datasets.build as b

    man = b.load_manifest()
    del man["envs"]["hopper"]["expert"]
    monkeypatch.setattr(b, "load_manifest", lambda: man)
    with pytest.raises(SystemExit, match="no .expert. behaviour policy for hopper .*python -m datasets.sac --env hopper"):
        b.build("hopper", "expert", 100, 0, tmp_path / "x.hdf5", quiet=True)
    assert not (tmp_path / "x.hdf5").exists()


def test_build_progress_in_a_log_is_a_plain_line_per_tenth(capsys, monkeypatch):
    """Without a terminal (a benchmark log) the builders' progress is ten plain lines, not bar frames."""
    from datasets.progress import progress

    monkeypatch.delenv("OFFRL_PROGRESS", raising=False)
    assert list(progress(30, "hopper-pure")) == list(range(30))
    lines = capsys.readouterr().err.splitlines()
    assert [l.split(",")[0] for l in lines] == [f"hopper-pure: {k}/30 steps" for k in range(3, 31, 3)]
    assert "\r" not in "".join(lines) and list(progress(5, "quiet", quiet=True)) == list(range(5))
    assert capsys.readouterr().err == ""


def test_minari_export_refuses_actions_recorded_unclipped(tiny_dataset):
    """A Minari dataset has no field for mjrl's convention, so an *-unclipped file is not exported as if applied."""
    from datasets.minari_export import export

    with pytest.raises(SystemExit, match="unclipped"):
        export(str(tiny_dataset("hopper", "pure-unclipped")), "offrl/hopper/pure-unclipped-v0")
