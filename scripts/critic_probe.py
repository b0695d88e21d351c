"""How a run's critic varies with the action and across states, against the reward it reads there.

``PYTHONPATH=. python scripts/critic_probe.py AGENT RUN_DIR [KEY=VALUE ...]`` loads the checkpoint of a
halfcheetah-mixed run of a learned-cost agent (a copy of RUN_DIR, under /tmp; KEY=VALUE: the run's ``--set``) and,
on 5 episodes of each dataset, prints min(Q1, Q2) at the actor's deterministic action, at the data's action, at a
zero action and at 16 uniform random ones; its spread over those random actions and over states; the learner's
mean reward there; and the actor's mean absolute action."""

import shutil
import sys
from pathlib import Path

import minari
import numpy as np
import torch

from baselines.cost import LearnedCost, centring_pairs
from offirl_bench.agents import resolve_agent
from offirl_bench.config import make_config
from offirl_bench.data import load_offline_data
from offirl_bench.logger import Logger
from offirl_bench.tasks import env_family, get_task

TASK = "halfcheetah-mixed"


def restored_agent(agent_name: str, run_dir: Path, overrides: list[str]):
    """The agent with the learner and cost of the run's last checkpoint (nothing trained further)."""
    copy = Path("/tmp/critic-probe") / agent_name
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(run_dir, copy)
    task = get_task(TASK)
    data = load_offline_data(task, with_rewards=False)
    cls = resolve_agent(agent_name)
    config = make_config(cls.Config, "standard", [*overrides, "model_error_starts=0"], env=env_family(task.env_id))
    agent = cls(config, seed=0, device="cpu")
    logger = Logger(copy, resume=True, quiet=True)
    if agent_name == "cameron":
        config.iterations = 1  # fit restores the checkpoint, whose iteration is past 1, and trains no further
        agent.fit(data, logger=logger)
        return agent
    generator = agent.start_learner(data, logger, with_reward=False)
    agent.learned_cost = LearnedCost(agent.dims, config, generator)
    agent.resume(logger)
    agent.learned_cost.centre(centring_pairs(data, agent.device))
    return agent


def min_q(sac, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """min(Q1, Q2) per row."""
    return sac.q_values(obs, action).min(0).values


def main(agent_name: str, run_dir: str, overrides: list[str]) -> None:
    torch.set_num_threads(1)
    agent = restored_agent(agent_name, Path(run_dir), overrides)
    sac, generator = agent.learner.sac, torch.Generator().manual_seed(1)
    print(f"learner updates {agent.learner.updates}")
    for dataset_id in get_task(TASK).datasets:
        episodes = list(minari.load_dataset(dataset_id).iterate_episodes())[:5]
        obs = torch.as_tensor(np.concatenate([e.observations[:-1] for e in episodes]), dtype=torch.float32)
        action = torch.as_tensor(np.concatenate([e.actions for e in episodes]), dtype=torch.float32)
        with torch.no_grad():
            actor = torch.as_tensor(agent.act(obs.numpy()), dtype=torch.float32)
            at_actor, at_data, at_zero = (min_q(sac, obs, a) for a in (actor, action, torch.zeros_like(action)))
            uniform = [torch.rand(action.shape, generator=generator) * 2 - 1 for _ in range(16)]
            random = torch.stack([min_q(sac, obs, a) for a in uniform])
            reward = agent.learned_cost.step_reward(obs, action)
        print(
            f"{dataset_id}: Q(actor) {at_actor.mean():.1f}, Q(data action) {at_data.mean():.1f}, "
            f"Q(0) {at_zero.mean():.1f}, Q(random) {random.mean():.1f}; "
            f"spread over random actions {random.std(0).mean():.2f}, over states {at_actor.std():.2f}; "
            f"reward {reward.mean():.2f}; |actor| {actor.abs().mean():.2f}"
        )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
