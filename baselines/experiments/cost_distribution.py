"""Train only a learned-cost agent's cost (no dynamics, no policy) on a task, then print its quantiles on each
dataset of the task and its reward quality.
Usage: python -m baselines.experiments.cost_distribution oril hopper-mixed [--set K=V ...]

The diagnostic behind the ORIL and TGR findings in leaderboard/diagnostics/README.md.
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from baselines.common import data_dims
from baselines.cost import LearnedCost
from offirl_bench.agents import resolve_agent
from offirl_bench.data import load_offline_data, read_transitions
from offirl_bench.evaluate import SATURATED_COST
from offirl_bench.logger import Logger
from offirl_bench.reward_quality import reward_quality
from offirl_bench.runner import task_config
from offirl_bench.tasks import get_task


def main(agent_name: str, task_id: str, overrides: list[str]) -> None:
    """Learn the cost as the agent's ``fit`` would (ORIL and TGR: ``cost_loss``), then report it."""
    torch.set_num_threads(1)
    task, cls = get_task(task_id), resolve_agent(agent_name)
    agent = cls(task_config(cls, task, "standard", overrides), seed=0, device="cpu")
    data = load_offline_data(task)
    generator = agent.make_generator()
    agent.learned_cost = LearnedCost(data_dims(data), agent.config, generator)
    logger = Logger(Path(tempfile.mkdtemp()), quiet=True)
    agent.learned_cost.train(agent.cost_loss(), data, generator, logger, agent.config.cost_updates, agent_name)
    for dataset_id in task.datasets:
        rows = read_transitions(dataset_id)
        idx = np.random.default_rng(0).choice(len(rows.obs), 5000)
        cost = agent.cost(rows.obs[idx], rows.action[idx])
        quantiles = np.quantile(cost, [0, 0.1, 0.5, 0.9, 1])
        saturated = np.mean(cost > SATURATED_COST)
        print(f"{dataset_id}: cost quantiles 0/10/50/90/100% {np.round(quantiles, 3)}, saturated {saturated:.3f}")
        with torch.no_grad():
            logits = agent.learned_cost.net.logits(torch.as_tensor(rows.obs[idx]), torch.as_tensor(rows.action[idx]))
        logit_quantiles = np.round(np.quantile(logits.numpy(), [0, 0.1, 0.5, 0.9, 1]), 1)
        print(f"{' ' * len(dataset_id)}  logit quantiles {logit_quantiles}")
    print(reward_quality(agent.cost, task))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("agent")
    parser.add_argument("task")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    args = parser.parse_args()
    main(args.agent, args.task, args.set)
