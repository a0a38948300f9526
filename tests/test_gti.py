"""gti.py: the planner's ELBO terms, subgoal relabelling, stage 2's filter, the task scores, the CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from benchmark import gti_probe
from datasets import maze as mz
from tests.conftest import load_script, run_cli

gti = load_script("gti")


def planner(prior="gaussian", modes=1):
    torch.manual_seed(0)
    return gti.SubgoalPlanner(4, 3, (16,), prior, modes)


def test_gaussian_kl_is_the_closed_form_per_dimension_and_reconstruction_the_scaled_squared_error():
    p = planner()
    scale = torch.tensor([1.0, 2.0, 0.5, 4.0])
    p.subgoal_scale.copy_(scale)
    state, subgoal = torch.randn(5, 4), torch.randn(5, 4)
    torch.manual_seed(1)
    total, reconstruction, kl, kl_per_dim = gti.planner_loss(p, state, subgoal, kl_weight=0.5)
    mean, logvar = p.posterior(state, subgoal)
    q = torch.distributions.Normal(mean, (0.5 * logvar).exp())
    expected_per_dim = torch.distributions.kl_divergence(q, torch.distributions.Normal(0.0, 1.0)).mean(0)
    torch.testing.assert_close(kl_per_dim, expected_per_dim)
    torch.testing.assert_close(kl, expected_per_dim.sum())
    torch.manual_seed(1)
    z = mean + (0.5 * logvar).exp() * torch.randn_like(mean)  # the same reparameterised sample
    error = p.decode(state, z) - subgoal
    torch.testing.assert_close(reconstruction, ((error / scale) ** 2).mean())
    torch.testing.assert_close(total, reconstruction + 0.5 * kl)
    p.subgoal_scale.fill_(1.0)  # --subgoal-scale none (robomimic): the plain mean squared error
    torch.manual_seed(1)
    torch.testing.assert_close(gti.planner_loss(p, state, subgoal, 0.5)[1], (error ** 2).mean())


def test_gmm_kl_is_the_one_sample_estimate_and_one_mode_matches_its_gaussian():
    p = planner("gmm", modes=1)
    state, subgoal = torch.randn(6, 4), torch.randn(6, 4)
    torch.manual_seed(2)
    _, _, kl, kl_per_dim = gti.planner_loss(p, state, subgoal, kl_weight=1.0)
    assert kl_per_dim is None  # a mixture's KL does not split by dimension
    mean, logvar = p.posterior(state, subgoal)
    torch.manual_seed(2)
    z = mean + (0.5 * logvar).exp() * torch.randn_like(mean)
    p_mean, p_logvar, log_w = p.prior_params(state)
    torch.testing.assert_close(log_w, torch.zeros(6, 1))  # one mode: weight 1
    log_q = torch.distributions.Normal(mean, (0.5 * logvar).exp()).log_prob(z).sum(-1)
    log_p = torch.distributions.Normal(p_mean[:, 0], (0.5 * p_logvar[:, 0]).exp()).log_prob(z).sum(-1)
    torch.testing.assert_close(kl, (log_q - log_p).mean())


def test_gmm_prior_samples_come_from_its_modes():
    p = planner("gmm", modes=3)
    with torch.no_grad():  # make the modes far apart and narrow, then every sample sits on one of them
        p.prior_net[-1].weight.zero_()
        means = torch.tensor([[10.0, 0, 0], [-10, 0, 0], [0, 10, 0]])
        per_mode = torch.cat([means, torch.full((3, 3), -20.0)], 1)  # (mean, log-variance) of each mode
        p.prior_net[-1].bias.copy_(torch.cat([per_mode.flatten(), torch.zeros(3)]))  # then equal logits
    p.decode = lambda state, z: z  # read z itself
    z = p.sample(torch.zeros(300, 4))
    assert torch.cdist(z, means).min(1).values.max() < 0.1  # log-variance clamped at -8: std 0.018
    assert len(torch.cdist(z, means).argmin(1).unique()) == 3  # all modes used (uniform weights)


def test_the_default_planner_samples_both_futures_of_a_state_and_robomimics_collapses_to_their_mean():
    """Every state has two futures, x + 1 and x - 1 (each with probability 1/2). Knowing which one saves 1/4 of
    robomimic's raw reconstruction error per row (1 on x, mean over 4 dims; 1/8 in data stds, x's future having
    std ~1.4) and costs the KL of about one bit (ln 2 = 0.69 nats): at robomimic's KL weight 1 the optimum ignores
    the latent and predicts the mean, x; at the default 0.01 the latent carries the branch and the samples land on
    both futures. Queried at x = 1.5: futures 0.5 and 2.5."""
    torch.manual_seed(0)
    state = torch.randn(2000, 4)
    subgoal = state + 0.05 * torch.randn(2000, 4)
    subgoal[:, 0] += torch.randint(0, 2, (2000,)) * 2.0 - 1.0
    query = torch.zeros(500, 4)
    query[:, 0] = 1.5
    near = lambda x, value: ((x - value).abs() < 0.3).float().mean()  # noqa: E731
    default, _ = gti_probe.train_planner(state, subgoal, gti.Args.kl_weight, subgoal.std(0), 3000, (64, 64), 1e-3)
    x = default.sample(query)[:, 0]
    assert near(x, 0.5) >= 0.25 and near(x, 2.5) >= 0.25, (near(x, 0.5), near(x, 2.5))
    robomimic, (_, _, kl_per_dim) = gti_probe.train_planner(state, subgoal, 1.0, None, 3000, (64, 64), 1e-3)
    x = robomimic.sample(query)[:, 0]
    assert near(x, 1.5) >= 0.9 and near(x, 0.5) + near(x, 2.5) <= 0.01 and max(kl_per_dim) < 0.01
    assert gti.Args.subgoal_scale == "std"


def test_subgoals_are_h_steps_ahead_and_clipped_at_the_episode_end():
    ends = np.array([0, 0, 0, 1, 0, 0, 1, 0], bool)  # episodes of 4 and 3 rows, then a cut one of 1
    last = gti.episode_last_rows(ends)
    np.testing.assert_array_equal(last, [3, 3, 3, 3, 6, 6, 6, 7])
    rows = np.arange(8)
    np.testing.assert_array_equal(gti.subgoal_indices(rows, 2, last), [1, 2, 3, 3, 5, 6, 6, 7])
    np.testing.assert_array_equal(gti.subgoal_indices(rows, 1, last), rows)  # H = 1: s_{t+1}
    np.testing.assert_array_equal(gti.subgoal_indices(rows, 10, last), [3, 3, 3, 3, 6, 6, 6, 7])
    # next_observations[index] is s_{t+H}: on an episode laid out as rows, obs[t + H] = next_obs[t + H - 1]
    obs = np.arange(9.0)[:, None]
    next_obs = obs[1:]
    idx = gti.subgoal_indices(np.arange(8), 3, gti.episode_last_rows(np.r_[np.zeros(7, bool), True]))
    np.testing.assert_array_equal(next_obs[idx][:5, 0], obs[3:8, 0])


def test_sampled_subgoals_planner_h_ahead_policy_within_the_window():
    n, H = 50, 4
    obs = np.zeros((n, 6), np.float32)
    obs[:, 0] = np.arange(n)  # x = the row's step
    next_obs = obs.copy()
    next_obs[:, 0] += 1
    ends = np.zeros(n, bool)
    ends[[19, 49]] = True
    torch.manual_seed(0)
    terminals = ends.copy()
    terminals[49] = False  # the second episode timed out: it never reached its goal
    data = gti.GoalData(obs, np.zeros((n, 2)), next_obs, ends, terminals, torch.device("cpu"), H, "window")
    state, _, _, planner_goal, policy_goal, reached = data.sample(4000)
    torch.testing.assert_close(reached, (state[:, 0] <= 19).float())  # goal-conditioned losses skip the rest
    t, end = state[:, 0], torch.where(state[:, 0] <= 19, 20.0, 50.0)  # s at the episode's end: step 20 / 50
    torch.testing.assert_close(planner_goal[:, 0], torch.minimum(t + H, end))
    ahead = policy_goal[:, 0] - t
    assert ahead.min() >= 1 and ahead.max() <= H
    inside = t + H <= end
    assert set(ahead[inside].tolist()) == {1.0, 2.0, 3.0, 4.0}  # k uniform in 1..H
    fixed = gti.GoalData(obs, np.zeros((n, 2)), next_obs, ends, ends, torch.device("cpu"), H, "fixed")
    state, _, _, planner_goal, policy_goal, _ = fixed.sample(100)
    torch.testing.assert_close(policy_goal, planner_goal)


def test_stage2_keeps_only_the_successful_rollouts():
    rows = [[(np.full(6, i, np.float32), np.full(2, i, np.float32))] * (i + 1) for i in range(4)]
    result = {"success": np.array([False, True, False, True]), "rows": rows}
    obs, actions = gti.successful_rows(result)
    assert len(obs) == 2 + 4 and set(obs[:, 0]) == {1.0, 3.0} and set(actions[:, 0]) == {1.0, 3.0}
    obs, actions = gti.successful_rows({"success": np.zeros(4, bool), "rows": rows})
    assert obs.shape == (0, 6) and actions.shape == (0, 2)


def test_masked_action_loss_averages_only_the_rows_that_reached_their_goal():
    torch.manual_seed(0)
    policy = gti.TanhPolicy(3, 2, (8,))
    x, a = torch.randn(6, 3), torch.rand(6, 2) * 2 - 1
    mask = torch.tensor([1.0, 0, 1, 0, 0, 1])
    per_row = ((policy(x) - a) ** 2).mean(-1)
    torch.testing.assert_close(gti.action_mse(policy, a, x, mask=mask), per_row[mask.bool()].mean())
    torch.testing.assert_close(gti.action_mse(policy, a, x), ((policy(x) - a) ** 2).mean())


def test_task_scores_use_each_tasks_references():
    assert gti.task_score("pointmaze-medium", "A", 1.0) == pytest.approx(100.0)
    assert gti.task_score("pointmaze-medium", "B", 0.01) == pytest.approx(0.0)  # B's random policy: 1% success
    assert gti.task_score("pointmaze-medium", "B", 0.505) == pytest.approx(50.0)
    assert gti.task_score("pointmaze-medium", "held_out", 0.5) == pytest.approx(50.0)


def test_cli_runs_both_stages_and_logs_every_policy_on_every_task(tiny_dataset, tmp_path):
    data = tiny_dataset("pointmaze-medium", "crossing")
    run_cli(["algorithms/gti.py", "--dataset-path", str(data), "--total-steps", "30", "--stage2-steps", "10",
             "--eval-every", "20", "--eval-episodes", "2", "--log-every", "10", "--stage2-rollouts", "4",
             "--batch-size", "16", "--policy-hidden", "32", "32", "--planner-hidden", "32", "--prior", "gmm",
             "--prior-modes", "2", "--device", "cpu", "--run-dir", str(tmp_path)])
    (run,) = tmp_path.glob("gti__pointmaze-medium-*")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["total_steps"] == 30 and summary["final_normalized_score"] is not None
    records = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    at_20 = next(r for r in records if r["step"] == 20 and "eval/normalized_score" in r)
    assert "eval/stage1/held_out/success" in at_20 and "eval/stage2/A/success" not in at_20
    final = next(r for r in records if r["step"] == 30 and "eval/normalized_score" in r)
    for policy in ("gcbc", "stage1", "stage2"):
        for task in ("A", "B", "held_out"):
            assert 0.0 <= final[f"eval/{policy}/{task}/success"] <= 1.0
    assert final["eval/normalized_score"] == final["eval/stage2/held_out/normalized_score"]
    assert any("stage2/rollout_success" in r for r in records)
    assert (run / "rollouts.png").exists()


def test_bad_input_is_a_clear_error(tiny_dataset, tmp_path):
    data = tiny_dataset("pointmaze-medium", "crossing")
    proc = run_cli(["algorithms/gti.py", "--env", "hopper", "--run-dir", str(tmp_path)], check=False)
    assert proc.returncode != 0 and "crossing tasks" in proc.stderr
    proc = run_cli(["algorithms/gti.py", "--dataset-path", str(data), "--total-steps", "10", "--stage2-steps", "10",
                    "--run-dir", str(tmp_path)], check=False)
    assert proc.returncode != 0 and "--stage2-steps must be" in proc.stderr
    maze2d = tiny_dataset("pointmaze-umaze", "maze2d")
    proc = run_cli(["algorithms/gti.py", "--env", "pointmaze-medium", "--dataset-path", str(maze2d), "--run-dir",
                    str(tmp_path)], check=False)
    assert proc.returncode != 0 and "trains on crossing data" in proc.stderr
    proc = run_cli(["algorithms/gti.py", "--dataset-path", str(data), "--subgoal-scale", "minmax", "--run-dir",
                    str(tmp_path)], check=False)
    assert proc.returncode != 0 and "unknown --subgoal-scale 'minmax'" in proc.stderr
    with pytest.raises(SystemExit, match="unknown --prior"):
        gti.SubgoalPlanner(4, 3, (8,), "flow", 1)


def test_recurrent_policy_windows_stay_in_one_episode_and_its_memory_steps_like_the_sequence():
    n, H = 30, 4
    obs = np.zeros((n, 6), np.float32)
    obs[:, 0] = np.arange(n)
    ends = np.zeros(n, bool)
    ends[[9, 29]] = True
    torch.manual_seed(0)
    data = gti.GoalData(obs, np.zeros((n, 2)), obs + 1, ends, ends, torch.device("cpu"), H)
    states, _, subgoal, inside = data.sample_windows(500)
    t0 = states[:, 0, 0]
    end = torch.where(t0 <= 9, 9.0, 29.0)
    torch.testing.assert_close(inside, (t0[:, None] + torch.arange(H) <= end[:, None]).float())
    torch.testing.assert_close(states[:, :, 0], torch.minimum(t0[:, None] + torch.arange(H), end[:, None]))
    torch.testing.assert_close(subgoal[:, 0], torch.minimum(t0 + H, end + 1))
    policy = gti.RecurrentSubgoalPolicy(8, 2, (16,), lstm_hidden=8)
    seq, g = torch.randn(3, H, 4), torch.randn(3, 4)
    whole, _ = policy(seq, g)
    memory, steps = None, []
    for k in range(H):  # a rollout steps one state at a time, carrying the memory
        a, memory = policy(seq[:, k:k + 1], g, memory)
        steps.append(a)
    torch.testing.assert_close(torch.cat(steps, 1), whole)


def test_cli_runs_the_recurrent_low_level_policy(tiny_dataset, tmp_path):
    data = tiny_dataset("pointmaze-medium", "crossing")
    run_cli(["algorithms/gti.py", "--dataset-path", str(data), "--low-level", "lstm", "--total-steps", "8",
             "--stage2-steps", "4", "--eval-every", "0", "--eval-episodes", "2", "--log-every", "4",
             "--stage2-rollouts", "2", "--batch-size", "8", "--policy-hidden", "16", "--planner-hidden", "16",
             "--no-plot", "--device", "cpu", "--run-dir", str(tmp_path)])
    (run,) = tmp_path.glob("gti__*")
    assert json.loads((run / "summary.json").read_text())["total_steps"] == 8
    # stage 1 trains the planner (a CVAE: reconstruction and KL) and the recurrent low level, stage 2 its own policy
    records = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    (stage1,) = [r for r in records if "train/low_level_loss" in r]
    (stage2,) = [r for r in records if "train/stage2_loss" in r]
    assert (stage1["step"], stage2["step"]) == (4, 8)
    assert all(0 <= stage1[f"train/{k}"] < float("inf") for k in ("low_level_loss", "reconstruction", "kl", "gcbc_loss"))
    assert 0 <= stage2["train/stage2_loss"] < float("inf")
    assert 0.0 <= next(r for r in records if "stage2/rollout_success" in r)["stage2/rollout_success"] <= 1.0


@pytest.mark.slow
def test_on_the_crossing_the_trained_planner_proposes_both_tasks_next_states_where_they_share_the_corridor():
    """Stage 1's planner at the defaults (20k steps) on the built crossing (300 demonstrations per task), its
    subgoals at states arriving in the corridor's exit cell from the south (benchmark.gti_probe), where a 5-NN
    classifier cannot name the task from the state and can from the state 10 steps ahead: each task's next states
    make at least 20% of the samples, most query states' own samples hold both, and the latent is used."""
    data, _ = mz.build_crossing("pointmaze-medium", np.random.default_rng(0), 0, episodes=300, quiet=True)
    separable = gti_probe.exit_separability(data)
    assert separable["state"] < 0.6 and separable["future"] > 0.9, separable
    result = gti_probe.measure(data, gti_probe.configs()["default"])
    assert result["A"] >= 0.2 and result["B"] >= 0.2 and result["queries_with_both"] >= 0.5, result
    assert max(result["kl_per_dim"]) > 0.05, result["kl_per_dim"]


def test_the_success_table_averages_each_policy_and_task_over_seeds_beside_the_random_policy(tmp_path):
    from benchmark import gti_table
    from tests.conftest import write_run

    for seed, rate, kept in ((0, 1.0, 0.4), (1, 0.5, 0.2)):
        run = write_run(tmp_path, f"gti__pointmaze-medium-crossing__s{seed}", "gti", ("pointmaze-medium", "crossing"),
                        seed, [0.0, 50.0], prior="gaussian", stage2_steps=10, eval_episodes=2)
        final = {"step": 20, "eval/normalized_score": 100 * rate} | {
            f"eval/{policy}/{task}/success": rate for policy in gti_table.POLICIES for task in gti_table.TASKS}
        with open(run / "metrics.jsonl", "a") as f:
            f.write(json.dumps({"step": 10, "stage2/rollout_success": kept}) + "\n" + json.dumps(final) + "\n")
    text = gti_table.table([tmp_path])
    assert "| random (uniform actions; 100 episodes, the score's 0) | 0 % | 1 % | 0 % |" in text
    assert "| GTI stage 1 (planner + subgoal policy) | 75 ± 25 % | 75 ± 25 % | 75 ± 25 % |" in text
    assert "(kept for stage 2): 30.0 ± 10.0 % (40.0 %, 20.0 % per seed)" in text
