"""morel.py: USAD and the threshold, HALT, the known reward and termination, GAE, CG, the NPG step, the CLI."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from tests.conftest import load_script, run_cli

morel = load_script("morel")


def test_disagreement_is_the_largest_pairwise_distance():
    preds = torch.tensor([[[0.0, 0.0]], [[3.0, 4.0]], [[0.0, 1.0]]])  # 3 models, 1 state-action, 2 dims
    assert morel.disagreement(preds).item() == pytest.approx(5.0)  # models 0 and 1: ||(3, 4)|| = 5
    two = torch.tensor([[[1.0, 1.0], [0.0, 0.0]], [[1.0, 2.0], [0.0, 2.0]]])  # 2 models, 2 state-actions
    torch.testing.assert_close(morel.disagreement(two), torch.tensor([1.0, 2.0]))


def test_threshold_rules():
    disc = torch.tensor([1.0, 2.0, 3.0, 6.0])
    assert morel.threshold_from(disc, "code", 0.5, 1.0).item() == pytest.approx(12.0)  # max / pessimism
    assert morel.threshold_from(disc, "code", 3.0, 1.0).item() == pytest.approx(2.0)
    assert morel.threshold_from(disc, "paper", 1.0, 2.0).item() == pytest.approx(3.0 + 2 * disc.std().item())


class LinearToyEnsemble(morel.DynamicsEnsemble):
    """Two models that move s by +1 and by +1 + spread(s) in every dimension: disc = spread * sqrt(D)."""

    def __init__(self, spread):
        super().__init__(11, 3, 2, 8, False)
        self.spread = spread

    def forward(self, obs, actions):
        s1 = obs + 0.0
        s1[..., 0] = 1.0  # healthy height, so only HALT can end a path
        s2 = s1.clone()
        s2[..., 2] += self.spread(obs)
        return torch.stack([s1, s2]), None


def test_halt_keeps_the_step_adds_the_halt_reward_and_ends_the_path():
    """Model disagreement grows with the step count (stored in dim 3): paths halt at the first step past it."""
    def spread(obs):
        return obs[..., 3]

    model = LinearToyEnsemble(spread)
    model.threshold.fill_(2.5)
    policy = morel.GaussianMLPPolicy(11, 3, 8, -20.0)  # (almost) deterministic

    class Clock(torch.nn.Module):  # s_3 counts steps: s_3 = t at step t
        def forward(self, obs, actions):
            s, _ = model.__class__.forward(model, obs, actions)
            s[..., 3] = obs[..., 3] + 1.0
            return s, None

    clock = Clock()
    clock.n, clock.threshold = 2, model.threshold
    args = morel.Args(horizon=10, paths_per_model=1, velocity_scale=1.0)
    starts = torch.zeros(2, 11)
    starts[:, 0] = 1.0
    once = morel.halt_rewards(-7.0, False, args.horizon, args.gamma)
    obs, actions, rewards, alive, terminal, halted = morel.model_rollouts(clock, policy, starts, args, "hopper", once)
    # disc at step t is t (one dim differs by s_3 = t): the first t with t > 2.5 is 3; steps 0..3 are kept
    assert alive.sum(1).tolist() == [4, 4] and halted.all() and terminal.all()
    r_known = morel.known_reward("hopper", obs[:, 3], actions[:, 3], obs[:, 3], 1.0)
    torch.testing.assert_close(rewards[:, 3], r_known - 7.0, rtol=1e-4, atol=1e-4)
    assert (rewards[:, 4:] == 0).all()
    # the paper's absorbing HALT: its reward again at each of the 6 steps left after step 3, discounted
    absorbing = morel.halt_rewards(-7.0, True, args.horizon, args.gamma)
    _, _, rewards_paper, *_ = morel.model_rollouts(clock, policy, starts, args, "hopper", absorbing)
    stay = sum(-7.0 * args.gamma ** k for k in range(1, 7))
    torch.testing.assert_close(rewards_paper[:, 3], r_known + stay, rtol=1e-4, atol=1e-4)
    assert absorbing[-1] == 0.0 and torch.allclose(absorbing[0], torch.tensor(sum(-7.0 * args.gamma ** k for k in range(1, 10))))


@pytest.mark.parametrize("env, tolerance", [("hopper", 0.01), ("walker2d", 0.02), ("halfcheetah", 0.5)])
def test_known_reward_and_termination_match_the_recorded_transitions(tiny_dataset, env, tolerance):
    """Terminations exactly; rewards within the stated mean error: the env's forward reward is a displacement over
    the step, which the trapezoid of the velocities estimates (hopper 0.0012, walker2d 0.0054 on medium-replay;
    halfcheetah, whose step is 0.05 s, 0.35 at a mean reward near 5, see the header)."""
    from datasets.load import load_hdf5

    d = load_hdf5(tiny_dataset(env, "medium"))
    scale = torch.ones(d["observations"].shape[1])
    scale[morel.N_POSITIONS[env]:] = 0.02
    o, a, o2 = (torch.as_tensor(d[k]) for k in ("observations", "actions", "next_observations"))
    r = morel.known_reward(env, o * scale, a, o2 * scale, 0.02).numpy()
    assert np.abs(r - d["rewards"]).mean() < tolerance
    np.testing.assert_array_equal(morel.known_termination(env, o2 * scale, 0.02).numpy(), d["terminals"])


def test_gae_by_hand():
    """Two paths, gamma 0.5, lambda 0.5: path 0 terminates after 2 steps (value 0 after), path 1 is cut by the
    horizon at 3 steps (bootstrapped with its last value)."""
    rewards = torch.tensor([[1.0, 2.0, 0.0], [1.0, 1.0, 1.0]])
    values = torch.tensor([[0.5, 1.0, 0.0], [2.0, 2.0, 2.0]])
    alive = torch.tensor([[True, True, False], [True, True, True]])
    terminal = torch.tensor([True, False])
    adv, ret = morel.gae(rewards, values, alive, terminal, 0.5, 0.5)
    d01, d00 = 2.0 + 0.0 - 1.0, 1.0 + 0.5 * 1.0 - 0.5  # path 0: deltas at t = 1, 0
    assert adv[0].tolist() == pytest.approx([d00 + 0.25 * d01, d01, 0.0])
    assert ret[0].tolist() == pytest.approx([1 + 0.5 * 2, 2.0, 0.0])
    d12 = 1.0 + 0.5 * 2.0 - 2.0  # bootstrap b_3 = b_2 = 2
    d11 = d10 = 1.0 + 0.5 * 2.0 - 2.0
    assert adv[1].tolist() == pytest.approx([d10 + 0.25 * d11 + 0.0625 * d12, d11 + 0.25 * d12, d12])
    assert ret[1].tolist() == pytest.approx([1.75, 1.5, 1.0])


def test_conjugate_gradient_solves_a_small_spd_system():
    g = torch.Generator().manual_seed(0)
    m = torch.randn(6, 6, generator=g, dtype=torch.float64)
    A = m @ m.T + 0.5 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, generator=g, dtype=torch.float64)
    x = morel.conjugate_gradient(lambda v: A @ v, b, iters=50)
    torch.testing.assert_close(x, torch.linalg.solve(A, b))


def test_fisher_vector_product_is_the_hessian_of_the_mean_kl():
    """The closed-form F v equals the double backward of mean_kl (mjrl's way) at the current parameters, for the
    log-std block and every layer's weights and biases, with the damping added."""
    torch.manual_seed(0)
    policy = morel.GaussianMLPPolicy(5, 3, 16, -0.25)
    with torch.no_grad():
        policy.net[-1].weight.normal_()  # undo the 0.01 init scale so every block of F is far from zero
        policy.log_std.copy_(torch.tensor([-0.5, 0.0, 0.3]))
    obs = torch.randn(300, 5, dtype=torch.float64)
    policy.double()
    params = list(policy.parameters())
    with torch.no_grad():
        old_mean, old_log_std = policy.net(obs), policy.log_std.clone()
    kl_grad = torch.autograd.grad(morel.mean_kl(policy, obs, old_mean, old_log_std), params, create_graph=True)
    flat = torch.cat([g.reshape(-1) for g in kl_grad])
    product = morel.fisher_vector_product(policy, obs, damping=1e-2)
    vs = [torch.randn(len(flat), generator=torch.Generator().manual_seed(seed), dtype=torch.float64) for seed in range(3)]
    kept = [v.clone() for v in vs]
    results = [product(v) for v in vs]  # checked after all calls: a result must not share the product's buffers
    for v, before, result in zip(vs, kept, results):
        torch.testing.assert_close(v, before)  # v is only read
        by_autograd = torch.cat([h.reshape(-1) for h in torch.autograd.grad(flat @ v, params, retain_graph=True)])
        torch.testing.assert_close(result, by_autograd + 1e-2 * v)


def test_npg_step_moves_the_policy_by_the_normalised_step_size():
    """alpha = sqrt(delta / g^T (F + damping)^-1 g) makes the quadratic model of the KL 1/2 alpha^2 x^T F x = delta / 2
    less what the damping takes: the realised KL is within 15% of delta / 2, and not above it (measured: 0.93)."""
    torch.manual_seed(0)
    policy = morel.GaussianMLPPolicy(4, 2, 16, -0.25)
    obs, actions, adv = torch.randn(4096, 4), torch.randn(4096, 2), torch.randn(4096)
    args = morel.Args(step_size=0.02, cg_iters=25, cg_damping=1e-3, min_log_std=-2.0)
    before = [p.detach().clone() for p in policy.parameters()]
    alpha, kl = morel.npg_step(policy, obs, actions, adv, args)
    assert 0.85 * 0.01 < kl.item() <= 0.01 * 1.01
    assert any(not torch.equal(b, p) for b, p in zip(before, policy.parameters()))


def test_cli_runs_and_rejects_bad_options(tiny_dataset, tmp_path):
    data = str(tiny_dataset("hopper", "pure"))
    common = ["algorithms/morel.py", "--dataset-path", data, "--threads", "1", "--device", "cpu", "--fit-epochs", "1",
              "--model-hidden", "32", "--horizon", "20", "--paths-per-model", "4", "--bc-epochs", "1"]
    run_cli([*common, "--total-steps", "2", "--eval-every", "2", "--eval-episodes", "1", "--run-dir", str(tmp_path)])
    (d,) = tmp_path.glob("morel__*")
    rows = [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()]
    assert "train/threshold" in rows[0] and "train/halted_fraction" in rows[1] and "eval/normalized_score" in rows[-1]
    assert 0.0 <= rows[1]["train/actions_outside_bounds"] <= 1.0
    config = json.loads((d / "config.json").read_text())
    assert config["pessimism_coef"] == 0.5 and config["fit_batch"] == 1000  # the BRAC-style config for `pure`
    # USAD's threshold is the largest disagreement over the data over the pessimism coefficient; HALT cuts paths
    assert rows[0]["train/threshold"] == pytest.approx(rows[0]["train/disc_max"] / 0.5, rel=1e-6)
    assert 0 < rows[0]["train/disc_mean"] <= rows[0]["train/disc_max"]
    for r in (r for r in rows if "train/halted_fraction" in r):
        assert 0.0 <= r["train/halted_fraction"] <= 1.0 and 1 <= r["train/path_length"] <= 20 and r["train/kl"] >= 0
    for flag, value, message in [("--pessimism-coef", "0", "must be > 0"), ("--horizon", "0", "must be a whole number >= 1"),
                                 ("--halt-reward", "low", "neither a number nor 'paper'")]:
        p = run_cli([*common, flag, value, "--run-dir", str(tmp_path / "bad")], check=False)
        assert p.returncode != 0 and message in p.stderr, (flag, p.stderr[-500:])


def test_an_interrupted_dynamics_fit_resumes_to_the_same_models():
    obs, actions, targets = torch.randn(64, 11), torch.randn(64, 3), torch.randn(64, 11)

    def fresh():
        torch.manual_seed(1)
        model = morel.DynamicsEnsemble(11, 3, 2, 16, False)
        return model, torch.optim.Adam(model.parameters(), lr=1e-3, fused=True), morel.FitProgress()

    model, optimizer, progress = fresh()
    torch.manual_seed(2)
    morel.fit_dynamics(model, optimizer, obs, actions, targets, 16, 3, progress, "cpu")
    assert progress.epochs == 3

    class Crash(Exception):
        pass

    saved = {}

    def checkpoint_then_crash():  # what save_checkpoint keeps, then the process dies
        saved.update(model=copy.deepcopy(part.state_dict()), optimizer=copy.deepcopy(part_opt.state_dict()),
                     progress=part_progress.state_dict(), rng=torch.get_rng_state())
        raise Crash

    part, part_opt, part_progress = fresh()
    torch.manual_seed(2)
    with pytest.raises(Crash):
        morel.fit_dynamics(part, part_opt, obs, actions, targets, 16, 3, part_progress, "cpu", checkpoint_then_crash, 1)
    assert saved["progress"]["epochs"] == 1
    resumed, resumed_opt, resumed_progress = fresh()  # a new process
    resumed.load_state_dict(saved["model"]), resumed_opt.load_state_dict(saved["optimizer"])
    resumed_progress.load_state_dict(saved["progress"]), torch.set_rng_state(saved["rng"])
    morel.fit_dynamics(resumed, resumed_opt, obs, actions, targets, 16, 3, resumed_progress, "cpu")
    assert resumed_progress.epochs == 3
    for a, b in zip(model.state_dict().values(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_resume_picks_up_a_checkpoint_written_during_the_fit(tiny_dataset, tmp_path):
    data = str(tiny_dataset("hopper", "pure"))
    common = ["algorithms/morel.py", "--dataset-path", data, "--threads", "1", "--device", "cpu", "--fit-epochs", "2",
              "--model-hidden", "32", "--horizon", "20", "--paths-per-model", "4", "--bc-epochs", "1",
              "--total-steps", "1", "--eval-episodes", "0", "--run-dir", str(tmp_path)]
    run_cli([*common, "--save-model"])
    (d,) = tmp_path.glob("morel__*")
    final = torch.load(d / "checkpoint.pt", weights_only=True)
    model = morel.DynamicsEnsemble(11, 3, 4, 32, False)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, fused=True)
    mid_fit = {"dynamics": final["dynamics"], "fit_optimizer": optimizer.state_dict(),
               "fit_progress": {"epochs": 1, "seconds": 1.5}, "step": 0, "train_s": 0.0, "wall_s": 2.0,
               "torch_rng": torch.get_rng_state()}
    torch.save(mid_fit, d / "checkpoint.pt")  # as if the first run had died after epoch 1 of the fit
    (d / "summary.json").unlink()
    p = run_cli([*common, "--resume"])
    assert "resumed the dynamics fit" in p.stderr and "after epoch 1" in p.stderr, p.stderr[-800:]
    assert (d / "summary.json").exists() and len(list(tmp_path.glob("morel__*"))) == 1
    fit_row = json.loads((d / "metrics.jsonl").read_text().splitlines()[0])
    assert fit_row["step"] == 0 and fit_row["speed/model_fit_s"] > 1.5  # the seconds before the crash count


def test_wall_time_counts_the_fit_once(tiny_dataset, tmp_path):
    data = str(tiny_dataset("hopper", "pure"))
    # a fit of many small minibatches, so that it is most of the run's time; --resume as benchmark.sh passes it
    run_cli(["algorithms/morel.py", "--dataset-path", data, "--threads", "1", "--device", "cpu", "--fit-epochs", "6",
             "--fit-batch", "4", "--model-hidden", "32", "--horizon", "10", "--paths-per-model", "2", "--bc-epochs", "1",
             "--total-steps", "1", "--eval-episodes", "0", "--resume", "--run-dir", str(tmp_path)])
    (d,) = tmp_path.glob("morel__*")
    rows = [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()]
    fit, last = rows[0]["speed/model_fit_s"], rows[-1]["wall_s"]
    assert fit <= last < 2 * fit, (fit, last)  # counted twice, the run's wall time would be at least 2 x the fit's


@pytest.mark.parametrize("clip", [False, True])
def test_clip_model_actions_feeds_the_models_the_action_the_env_applies(clip):
    """A policy whose mean is 5 (beyond the env's [-1, 1]): the models see 5 (the code's +-100 clamp) or, with
    --clip-model-actions, 1; the stored action (its log-prob drives the policy gradient) stays the sampled one."""
    seen = []

    class Recorder(torch.nn.Module):
        n, threshold = 2, torch.tensor(float("inf"))

        def forward(self, obs, actions):
            seen.append(actions.clone())
            s = obs + 0.0
            s[..., 0] = 1.0
            return torch.stack([s, s]), None

    policy = morel.GaussianMLPPolicy(11, 3, 8, -20.0)
    with torch.no_grad():
        policy.net[-1].weight.zero_()
        policy.net[-1].bias.fill_(5.0)
    args = morel.Args(horizon=3, paths_per_model=1, velocity_scale=1.0, clip_model_actions=clip)
    starts = torch.zeros(2, 11)
    starts[:, 0] = 1.0
    _, actions, *_ = morel.model_rollouts(Recorder(), policy, starts, args, "hopper",
                                          morel.halt_rewards(0.0, False, args.horizon, args.gamma))
    torch.testing.assert_close(torch.stack(seen).max(), torch.tensor(1.0 if clip else 5.0), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(actions.max(), torch.tensor(5.0), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("recorded, given, expected", [("as applied", None, True), ("unclipped", None, False),
                                                        (None, None, True), ("as applied", False, False),
                                                        ("unclipped", True, True)])
def test_clip_model_actions_unset_follows_the_datas_action_convention(recorded, given, expected):
    """Unset, --clip-model-actions clips where the data holds the actions the env applied (or says nothing) and
    feeds the sampled action where the data records mjrl's unclipped samples; a value given is kept."""
    args = morel.Args(dataset="pure", clip_model_actions=given)
    morel.resolve_config(args, {"attrs": {} if recorded is None else {"actions_recorded": recorded}})
    assert args.clip_model_actions is expected


def test_dynamics_from_reuses_another_runs_fit(tiny_dataset, tmp_path):
    """A run writes its fitted models to dynamics.pt, which outlives the run (checkpoint.pt does not, without
    --save-model); a second run with --dynamics-from that file skips the fit (and writes no dynamics.pt of its own),
    plans with the first run's models (the same weights and, with the same options, the same threshold) and refuses
    a file that holds no finished fit."""
    data = str(tiny_dataset("hopper", "pure"))
    common = ["algorithms/morel.py", "--dataset-path", data, "--threads", "1", "--device", "cpu", "--fit-epochs", "2",
              "--model-hidden", "32", "--horizon", "20", "--paths-per-model", "4", "--bc-epochs", "1",
              "--total-steps", "1", "--eval-episodes", "0", "--save-model"]
    run_cli([*common, "--run-dir", str(tmp_path / "a")])
    (a,) = (tmp_path / "a").glob("morel__*")
    fitted = torch.load(a / "dynamics.pt", weights_only=True)
    assert set(fitted) == {"dynamics"}
    run_cli([*common, "--run-dir", str(tmp_path / "b"), "--dynamics-from", str(a / "dynamics.pt"),
             "--clip-model-actions", "False"])
    (b,) = (tmp_path / "b").glob("morel__*")
    assert not (b / "dynamics.pt").exists()
    first, second = (torch.load(d / "checkpoint.pt", weights_only=True)["dynamics"] for d in (a, b))
    assert all(torch.equal(first[k], second[k]) for k in first)  # threshold included
    assert fitted["dynamics"].keys() == first.keys() and all(torch.equal(v, first[k]) for k, v in fitted["dynamics"].items())
    row_a, row_b = (json.loads((d / "metrics.jsonl").read_text().splitlines()[0]) for d in (a, b))
    assert row_b["speed/model_fit_s"] == 0.0 and row_b["train/threshold"] == row_a["train/threshold"]
    assert row_b["train/dynamics_loss"] == pytest.approx(row_a["train/dynamics_loss"], rel=0.5)
    # a run whose fit ended before it wrote dynamics.pt (older code) writes it when resumed, from its checkpoint
    (a / "summary.json").unlink()
    (a / "dynamics.pt").unlink()
    run_cli([*common[:-5], "--total-steps", "2", "--eval-episodes", "0", "--save-model", "--run-dir", str(tmp_path / "a"),
             "--resume"])
    assert [d.name for d in (tmp_path / "a").glob("morel__*")] == [a.name]  # resumed, not a new run
    assert json.loads((a / "summary.json").read_text())["total_steps"] == 2
    assert all(torch.equal(v, first[k]) for k, v in torch.load(a / "dynamics.pt", weights_only=True)["dynamics"].items())
    mid_fit = torch.load(a / "checkpoint.pt", weights_only=True) | {"fit_progress": {"epochs": 1, "seconds": 1.0}}
    torch.save(mid_fit, tmp_path / "mid.pt")
    p = run_cli([*common, "--run-dir", str(tmp_path / "c"), "--dynamics-from", str(tmp_path / "mid.pt")], check=False)
    assert p.returncode != 0 and "holds no finished fit" in p.stderr, p.stderr[-500:]


def test_morel_table_reads_each_variant_and_the_model_to_real_ratio(tmp_path):
    """Two hand-made runs: the ratio is the mean model return over the last 10 x last iterations over the mean
    real return of the last `last` evaluations; the variant comes from the config."""
    from benchmark.morel_table import table

    def run(name, dataset, model_returns, real_returns, **config):
        d = tmp_path / "runs" / name
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"dataset": dataset, "pessimism_coef": 0.5} | config))
        rows = [{"step": 0, "train/threshold": 0.05}]
        for i, (m, r) in enumerate(zip(model_returns, real_returns)):
            rows += [{"step": 10 * i + k, "train/model_return": m, "train/halted_fraction": 0.1} for k in range(1, 11)]
            rows.append({"step": 10 * (i + 1), "eval/return_mean": r, "eval/normalized_score": r / 10})
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (d / "summary.json").write_text(json.dumps({"final_normalized_score": real_returns[-1] / 10,
                                                    "total_steps": 10 * len(real_returns)}))

    run("morel__hopper-pure__s0__a", "pure", [100, 900, 1100], [1000, 400, 100])
    run("morel__hopper-pure__s0__b", "pure-unclipped", [500, 500, 500], [400, 500, 600], pessimism_coef=2.0,
        clip_model_actions=True)
    run("morel__hopper-medium__s0__c", "medium", [700, 700], [350, 350], pessimism_coef=3.0, horizon=1000)
    text = table([tmp_path / "runs"], last=2).splitlines()
    assert text[2].startswith("| medium | horizon 1000 | 350 (35.0) |")  # the d4rl config's own 3.0 is its default
    text = [text[0], text[1], *text[3:]]
    assert text[2] == "| pure | official default | 100 (10.0) | 1000 (100.0), 10 | 4.00 | 10.0 % | 0.0500 |"  # 1000 / 250
    assert text[3].startswith("| pure | data recorded unclipped (mjrl), threshold max / 2, model actions clipped | "
                              "600 (60.0) | 600 (60.0), 30 | 0.91 |")  # 500 / 550
