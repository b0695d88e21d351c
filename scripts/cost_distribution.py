"""Train only a learned-cost agent's cost (no dynamics, no policy) on a task, then print its quantiles on each
Hopper dataset kind and its reward quality.  Usage: python scripts/cost_distribution.py oril hopper-mixed [--set K=V ...]

The diagnostic behind the ORIL and TGR findings in leaderboard/diagnostics/README.md.
"""

import sys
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
    env = task.env_id.split("-")[0].lower()
    for kind in ("expert", "medium", "random"):
        rows = read_transitions(f"offirl/{env}/{kind}-v0")
        idx = np.random.default_rng(0).choice(len(rows.obs), 5000)
        quantiles = np.quantile(agent.cost(rows.obs[idx], rows.action[idx]), [0, 0.1, 0.5, 0.9, 1])
        print(f"{kind:>6} cost quantiles 0/10/50/90/100%: {np.round(quantiles, 3)}")
    print(reward_quality(agent.cost, task))


if __name__ == "__main__":
    args = sys.argv[1:]
    main(args[0], args[1], [a for a in args[2:] if a != "--set"])
