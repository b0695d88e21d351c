"""Train only a learned-cost agent's cost (no dynamics, no policy) on a task, then print its quantiles on each
dataset of the task and its reward quality.
Usage: python -m baselines.experiments.cost_distribution oril hopper-mixed [--set K=V ...]

The diagnostic behind the ORIL and TGR findings in leaderboard/diagnostics/README.md.
"""

import argparse
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from offirl_bench.agents import resolve_agent
from offirl_bench.config import make_config
from offirl_bench.data import load_offline_data, read_transitions
from offirl_bench.logger import Logger
from offirl_bench.reward_quality import reward_quality
from offirl_bench.tasks import get_task


def main(agent_name: str, task_id: str, overrides: list[str]) -> None:
    """Learn the cost as the agent's ``fit`` would, then report it."""
    torch.set_num_threads(1)
    task, cls = get_task(task_id), resolve_agent(agent_name)
    agent = cls(make_config(cls.Config, "standard", overrides), seed=0, device="cpu")
    data = load_offline_data(task)
    agent.learner = SimpleNamespace(generator=agent.setup(data))  # prepare_reward samples with the learner's
    agent.prepare_reward(data, Logger(Path(tempfile.mkdtemp()), quiet=True), None)
    for dataset_id in task.datasets:
        rows = read_transitions(dataset_id)
        idx = np.random.default_rng(0).choice(len(rows.obs), 5000)
        quantiles = np.quantile(agent.cost(rows.obs[idx], rows.action[idx]), [0, 0.1, 0.5, 0.9, 1])
        print(f"{dataset_id}: cost quantiles 0/10/50/90/100% {np.round(quantiles, 3)}")
    print(reward_quality(agent.cost, task))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("agent")
    parser.add_argument("task")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    args = parser.parse_args()
    main(args.agent, args.task, args.set)
