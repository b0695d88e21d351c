"""The diagnostic experiments that read a finished run."""

import numpy as np
import pytest
import torch

from baselines.cost import absorbing_reward
from baselines.experiments.critic_on_policy import load_critic, play, realised_values
from baselines.experiments.critic_on_policy import main as probe
from baselines.oril import ORIL
from baselines.termination import hopper_terminated
from offirl_bench.cli import main
from offirl_bench.data import load_offline_data
from offirl_bench.envs import make_env
from offirl_bench.tasks import get_task


def test_critic_probe_reads_the_runs_critics_and_its_values_obey_the_bellman_sum(tiny_suite, tmp_path, capsys):
    args = ("eval", "--agent", "oril", "--task", "hopper-mixed", "--budget", "smoke", "--out", str(tmp_path))
    assert main([*args, "--set", "learner.critic_layer_norm=true"]) == 0
    (run_dir,) = (tmp_path / "hopper-mixed").glob("oril@smoke*/seed-0")
    agent = ORIL.load(run_dir / "agent.pt")
    critic = load_critic(run_dir / "checkpoint.pt", agent)  # strict: a missing or extra weight would raise
    episode = play(agent, critic, make_env("Hopper-v5"), seed=1_000_000)
    values = realised_values(episode, agent)
    gamma, reward = agent.config.learner.gamma, episode["reward"]
    assert len(values) == len(episode["q"]) == len(reward) > 0
    assert np.all(np.isfinite(episode["q"]))
    np.testing.assert_allclose(values[:-1], reward[:-1] + gamma * values[1:], rtol=1e-6)
    tail = absorbing_reward(agent.config.absorbing_cost, agent.config.reward_form) / (1 - gamma)
    expected_last = reward[-1] + gamma * (tail if episode["terminated"] else 0.0)
    assert values[-1] == pytest.approx(expected_last)
    probe(run_dir, episodes=1, every=10, agent_name=None, task_id=None, overrides=[], starts=5, dataset_pairs=8)
    printed = capsys.readouterr().out
    ceiling = critic.output_range()[1].min().item()
    assert f"min(Q1, Q2) is at most {ceiling:.1f}" in printed and "episode seed 1000000" in printed
    assert "at 5 episode starts of D: Q of the action of data" in printed
    per_dataset = [line for line in printed.splitlines() if ": Q of the policy's action" in line]
    assert [line.split(":")[0] for line in per_dataset] == list(get_task("hopper-mixed").datasets)
    assert all("; reward " in line for line in per_dataset)
    assert all(q <= ceiling + 1e-4 for q in episode["q"])


def test_the_bench_times_its_cases_in_turn_every_round():
    """Round-robin blocks: a change of load between rounds falls on every case, so one run's ratios compare."""
    from baselines.experiments.bench import interleaved_rates

    calls = []
    steps = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    rates = interleaved_rates(steps, repeats=3, per_repeat=2, warmup=1)
    assert calls == ["a", "b"] + ["a", "a", "b", "b"] * 3
    assert rates.keys() == {"a", "b"} and all(rate > 0 for rate in rates.values())


def test_model_probe_sets_the_runs_own_ensemble_against_the_simulator(tiny_suite, tmp_path, capsys):
    from baselines.experiments.model_on_policy import main as model_probe

    args = ("eval", "--agent", "combo", "--task", "hopper-medium", "--budget", "smoke", "--out", str(tmp_path))
    assert main(list(args)) == 0
    (run_dir,) = (tmp_path / "hopper-medium").glob("combo@smoke*/seed-0")
    model_probe(run_dir / "checkpoint.pt", "combo", "hopper-medium", 0, [], episodes=2, draws=3, budget="smoke")
    printed = capsys.readouterr().out
    assert "ensemble: from the cache" in printed  # the run's ensemble, not one trained again
    assert printed.count("episode seed") == 2 and printed.count("drift after 5, 10, 15, 20 steps") == 2


def test_the_model_probe_names_the_hopper_check_a_state_fails():
    import torch

    from baselines.experiments.model_on_policy import hopper_failed_check

    healthy = torch.tensor([1.2, 0.0, *[0.0] * 9])
    low, tilted, wild = healthy.clone(), healthy.clone(), healthy.clone()
    low[0], tilted[1], wild[5] = 0.6, 0.25, 150.0
    assert hopper_failed_check(torch.stack([healthy, low, tilted, wild])) == ["", "height", "angle", "range"]


def test_model_reward_probe_sets_the_models_reward_beside_the_simulators_on_the_policys_play(
    tiny_suite, tmp_path, capsys
):
    from baselines.experiments.critic_on_policy import agent_from_checkpoint, play_episode
    from baselines.experiments.model_reward_on_policy import main as reward_probe
    from offirl_bench.tasks import get_task

    args = ("eval", "--agent", "combo", "--task", "hopper-medium", "--budget", "smoke", "--out", str(tmp_path))
    assert main(list(args)) == 0
    (run_dir,) = (tmp_path / "hopper-medium").glob("combo@smoke*/seed-0")
    reward_probe(run_dir / "checkpoint.pt", "combo", "hopper-medium", 0, [], episodes=1, budget="smoke")
    printed = capsys.readouterr().out
    assert "ensemble: from the cache" in printed and printed.count("episode seed 1000000") == 1
    agent = agent_from_checkpoint(run_dir / "checkpoint.pt", "combo", get_task("hopper-medium"), [], "smoke")
    episode = play_episode(agent, make_env("Hopper-v5"), 1_000_000)
    line = next(line for line in printed.splitlines() if line.startswith("episode seed 1000000"))
    assert f"true reward per step {episode['env_reward'].mean():.3f}," in line


def test_dynamics_outputs_reads_the_runs_cached_ensemble_and_splits_its_outputs(tiny_suite, tmp_path, capsys):
    from baselines.experiments.dynamics_outputs import main as outputs_probe
    from baselines.experiments.dynamics_outputs import output_groups

    groups = output_groups("Ant-v5", 105, with_reward=True)
    assert [(g.start, g.stop) for g in groups.values()] == [(0, 13), (13, 27), (27, 105), (105, 106)]
    assert list(output_groups("Hopper-v5", 11, with_reward=False)) == ["positions", "velocities"]
    with pytest.raises(SystemExit, match="no readable cached ensemble"):
        outputs_probe("combo", "hopper-medium", 7, [], budget="smoke")  # no test runs seed 7
    args = ("eval", "--agent", "combo", "--task", "hopper-medium", "--budget", "smoke", "--out", str(tmp_path))
    assert main(list(args)) == 0
    outputs_probe("combo", "hopper-medium", 0, [], budget="smoke", mse_updates=20)
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("a plain network, 20 updates by mean squared error")
    data = load_offline_data(get_task("hopper-medium")).all()
    rows = np.random.default_rng(0).choice(len(data.obs), min(5000, len(data.obs)), replace=False)
    fallen = hopper_terminated(torch.as_tensor(data.next_obs[rows])).float().mean()
    assert f"termination after one step: data {fallen:.4f}, mean prediction" in "\n".join(lines)
    shares = [float(line.rsplit(" ", 1)[1]) for line in lines if "share of the weighted error" in line]
    assert len(shares) == 3 and sum(shares) == pytest.approx(1, abs=0.005)
    assert any(line.startswith("mean |a| 0.0-0.3") for line in lines)
    outputs_probe("combo", "hopper-medium", 7, [], budget="smoke", train=True)  # trains seed 7's and caches it
    outputs_probe("combo", "hopper-medium", 7, [], budget="smoke")
    assert capsys.readouterr().out.count("termination after one step") == 2


def test_the_cost_probe_learns_what_each_agent_learns_before_its_learner_starts():
    """ORIL's cost for ``cost_updates`` with its own loss; CAMERON's warm-up with the adversarial loss."""
    from baselines.cameron import CAMERON, adversarial_cost_loss
    from baselines.experiments.cost_distribution import cost_learning
    from offirl_bench.config import make_config

    oril = ORIL(make_config(ORIL.Config, "smoke"), seed=0, device="cpu")
    assert cost_learning(oril)[1] == oril.config.cost_updates
    cameron = CAMERON(make_config(CAMERON.Config, "smoke", ["cost_warmup_updates=7"]), seed=0, device="cpu")
    assert cost_learning(cameron) == (adversarial_cost_loss, 7)
