"""Train only a learned-cost agent's cost (no dynamics, no policy) on a task, then print its quantiles on each
dataset of the task and on the simulator held at a zero action, and its reward quality.
Usage: python -m baselines.experiments.cost_distribution oril hopper-mixed [--set K=V ...]

ORIL and TGR learn their cost as their ``fit`` does; CAMERON learns its warm-up (``--set
cost_warmup_updates=N``: the adversarial loss on ``D_E`` against the exploratory data). The diagnostic behind
the ORIL and TGR findings in leaderboard/diagnostics/README.md, and behind CAMERON's on halfcheetah-mixed.
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from baselines.cameron import adversarial_cost_loss
from baselines.common import data_dims
from baselines.cost import CostLoss, LearnedCost
from offirl_bench.agents import resolve_agent
from offirl_bench.data import load_offline_data, read_transitions
from offirl_bench.envs import make_env
from offirl_bench.evaluate import SATURATED_COST
from offirl_bench.logger import Logger
from offirl_bench.reward_quality import reward_quality
from offirl_bench.runner import task_config
from offirl_bench.tasks import get_task


def cost_learning(agent) -> tuple[CostLoss, int]:
    """The loss and the update count of the cost an agent learns before its learner starts: ORIL's and TGR's
    ``cost_loss`` for ``cost_updates``, CAMERON's adversarial loss for ``cost_warmup_updates``."""
    if hasattr(agent, "cost_loss"):
        return agent.cost_loss(), agent.config.cost_updates
    return adversarial_cost_loss, agent.config.cost_warmup_updates


def standing_still(task, steps: int = 300, settle: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's states held at a zero action from a reset (seed 0), once ``settle`` steps have passed,
    with that action."""
    env = make_env(task.env_id, **task.env_kwargs)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    obs = np.array([env.step(zero)[0] for _ in range(steps)][settle:], dtype=np.float32)
    return obs, np.tile(zero, (len(obs), 1))


def print_spread(agent, label: str, obs: np.ndarray, action: np.ndarray) -> None:
    """The cost's and its logit's means and quantiles on these pairs, and the share of saturated costs."""
    cost = agent.cost(obs, action)
    quantiles = np.quantile(cost, [0, 0.1, 0.5, 0.9, 1])
    saturated = np.mean(cost > SATURATED_COST)
    print(
        f"{label}: cost mean {cost.mean():.3f}, quantiles 0/10/50/90/100% {np.round(quantiles, 3)}, "
        f"saturated {saturated:.3f}"
    )
    with torch.no_grad():
        logits = agent.learned_cost.net.logits(torch.as_tensor(obs), torch.as_tensor(action)).numpy()
    logit_quantiles = np.round(np.quantile(logits, [0, 0.1, 0.5, 0.9, 1]), 1)
    print(f"{' ' * len(label)}  logit mean {logits.mean():.2f}, quantiles {logit_quantiles}")


def main(agent_name: str, task_id: str, overrides: list[str]) -> None:
    """Learn the cost as the agent would before its learner starts (:func:`cost_learning`), then report it."""
    torch.set_num_threads(1)
    task, cls = get_task(task_id), resolve_agent(agent_name)
    agent = cls(task_config(cls, task, "standard", overrides), seed=0, device="cpu")
    data = load_offline_data(task)
    generator = agent.make_generator()
    agent.learned_cost = LearnedCost(data_dims(data), agent.config, generator)
    logger = Logger(Path(tempfile.mkdtemp()), quiet=True)
    loss, updates = cost_learning(agent)
    agent.learned_cost.train(loss, data, generator, logger, updates, agent_name)
    for dataset_id in task.datasets:
        rows = read_transitions(dataset_id)
        idx = np.random.default_rng(0).choice(len(rows.obs), 5000)
        print_spread(agent, dataset_id, rows.obs[idx], rows.action[idx])
    print_spread(agent, "standing still (zero action)", *standing_still(task))
    print(reward_quality(agent.cost, task))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("agent")
    parser.add_argument("task")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    args = parser.parse_args()
    main(args.agent, args.task, args.set)
