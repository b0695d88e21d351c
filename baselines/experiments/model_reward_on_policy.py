"""The learned model's reward against the simulator's along a true-reward agent's own play.
Usage: python -m baselines.experiments.model_reward_on_policy CHECKPOINT --agent NAME --task TASK --seed N
       [--budget NAME] [--set K=V ...] [--episodes N]

A model-based agent that sees the true reward (COMBO) learns it as one output of its dynamics ensemble, and its
critic learns from the rewards of model rollouts. Where the policy's real return is far below what the model
promises, this says how far, on the same state-action pairs: for a sample of ``D``'s rows, and for each
evaluation episode played with the deterministic policy in the real environment, the true and the predicted
(elites' mean) reward per step and their correlation, with the actions' mean magnitude and the share of action
components within 0.05 of the bounds. The ensemble is the run's own, read from the dynamics cache as
:mod:`baselines.experiments.model_on_policy` reads it. The diagnostic behind the Ant finding of COMBO in
leaderboard/diagnostics/README.md ("ant-mixed").
"""

from pathlib import Path

import numpy as np
import torch

from baselines.dynamics import cached_dynamics
from baselines.experiments.critic_on_policy import agent_from_checkpoint, play_episode
from baselines.experiments.model_on_policy import checkpoint_parser
from offirl_bench.agents import uses_true_reward
from offirl_bench.data import load_offline_data
from offirl_bench.envs import make_env
from offirl_bench.tasks import get_task

DATA_ROWS = 5000


def compare(model, obs: np.ndarray, action: np.ndarray, reward: np.ndarray) -> str:
    """True against predicted reward per step on the rows, and how hard their actions push the bounds."""
    predicted = model.mean_reward(torch.as_tensor(obs), torch.as_tensor(action)).numpy()
    return (
        f"true reward per step {reward.mean():.3f}, the model's {predicted.mean():.3f} "
        f"(correlation {np.corrcoef(predicted, reward)[0, 1]:.3f}); mean |a| {np.abs(action).mean():.3f}, "
        f"share of |a| > 0.95: {(np.abs(action) > 0.95).mean():.3f}"
    )


def main(checkpoint: Path, agent_name: str, task_id: str, seed: int, overrides, episodes: int, budget: str) -> None:
    """Print the comparison on a sample of ``D`` and on ``episodes`` of the task's protocol."""
    torch.set_num_threads(1)
    task = get_task(task_id)
    agent = agent_from_checkpoint(checkpoint, agent_name, task, overrides, budget)
    if not uses_true_reward(type(agent)):
        raise SystemExit(f"model_reward_on_policy: {agent_name}'s model predicts no reward")
    data = load_offline_data(task, with_rewards=True).all()
    model, report = cached_dynamics(data, task.env_id, agent.config.dynamics, True, seed, torch.device("cpu"))
    print(f"ensemble: {'from the cache' if report['cached'] else 'trained now (no cached one matched)'}")
    rows = np.random.default_rng(seed).choice(len(data.obs), min(DATA_ROWS, len(data.obs)), replace=False)
    print(f"{len(rows)} rows of D:", compare(model, data.obs[rows], data.action[rows], data.reward[rows]))
    env = make_env(task.env_id, **task.env_kwargs)
    for episode_seed in task.protocol.seeds()[:episodes]:
        episode = play_episode(agent, env, episode_seed)
        steps = len(episode["action"])
        line = compare(model, episode["obs"][:-1], episode["action"], episode["env_reward"])
        print(f"episode seed {episode_seed}, {steps} steps:", line)


if __name__ == "__main__":
    args = checkpoint_parser(__doc__.splitlines()[0]).parse_args()
    main(args.checkpoint, args.agent, args.task, args.seed, args.overrides, args.episodes, args.budget)
