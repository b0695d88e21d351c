"""What a cost learned first on a task's data says about each dataset and about a policy that stands still.

``PYTHONPATH=. python scripts/cost_probe.py [UPDATES] [TASK]`` trains ORIL's PU cost and CAMERON's adversarial
cost (``cost_warmup_updates``: ``D_E`` against the exploratory data) for UPDATES updates (default 10000) on TASK
(default halfcheetah-mixed) at the standard budget, from a generator seeded 0 (not a run's), and prints, per
cost: the mean cost and mean logit on 20 episodes of each of the environment's datasets, on their states with a
zero action, and on the states of the simulator standing still (zero action from a reset, steps 100-300), and
the Pearson correlation of ``-c`` and of ``-logit`` with the true reward over those episodes."""

import sys

import gymnasium as gym
import minari
import numpy as np
import torch

from baselines.cameron import adversarial_cost_loss
from baselines.common import data_dims
from baselines.cost import LearnedCost
from offirl_bench.agents import resolve_agent
from offirl_bench.config import make_config
from offirl_bench.data import load_offline_data
from offirl_bench.logger import Logger
from offirl_bench.tasks import env_family, get_task


def dataset_pairs(dataset_ids: tuple[str, ...], episodes: int = 20) -> dict[str, tuple[np.ndarray, ...]]:
    """``(obs, action, reward)`` of the first ``episodes`` episodes of each dataset, by the dataset's kind."""
    pairs = {}
    for dataset_id in dataset_ids:
        chosen = list(minari.load_dataset(dataset_id).iterate_episodes())[:episodes]
        pairs[dataset_id.split("/")[-1].split("-")[0]] = tuple(
            np.concatenate(parts)
            for parts in zip(*((e.observations[:-1], e.actions, e.rewards) for e in chosen), strict=True)
        )
    return pairs


def standing_still(env_id: str) -> np.ndarray:
    """States of the simulator held at a zero action, steps 100-300 after a reset (seed 0)."""
    env = gym.make(env_id)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape)
    states = [env.step(zero)[0] for _ in range(300)]
    return np.array(states[100:], dtype=np.float32)


def report(name: str, cost: LearnedCost, pairs: dict, still: np.ndarray) -> None:
    """One line: the cost and logit means per set, and the Pearson correlations with the true reward."""

    def logits(obs, action):
        with torch.no_grad():
            return cost.net.logits(torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(action)).numpy()

    sets = {kind: (obs, action) for kind, (obs, action, _) in pairs.items()}
    sets.update({f"{kind}, zero action": (obs, np.zeros_like(action)) for kind, (obs, action, _) in pairs.items()})
    sets["standing still"] = (still, np.zeros((len(still), next(iter(pairs.values()))[1].shape[1]), np.float32))
    parts = []
    for label, (obs, action) in sets.items():
        z = logits(obs, action.astype(np.float32))
        parts.append(f"{label}: c {(1 / (1 + np.exp(-z))).mean():.3f}, z {z.mean():.2f}")
    obs, action, reward = (np.concatenate(column) for column in zip(*pairs.values(), strict=True))
    z = logits(obs, action.astype(np.float32))
    c = 1 / (1 + np.exp(-z))
    parts.append(
        f"Pearson(-c, r) {np.corrcoef(-c, reward)[0, 1]:.3f}, Pearson(-z, r) {np.corrcoef(-z, reward)[0, 1]:.3f}"
    )
    print(f"{name}: " + " | ".join(parts), flush=True)


def main(updates: int, task_name: str) -> None:
    torch.set_num_threads(1)
    task = get_task(task_name)
    data = load_offline_data(task, with_rewards=False)
    pairs, still = dataset_pairs(task.datasets), standing_still(task.env_id)
    for agent in ("oril", "cameron"):
        cls = resolve_agent(agent)
        config = make_config(cls.Config, "standard", env=env_family(task.env_id))
        generator = torch.Generator().manual_seed(0)
        cost = LearnedCost(data_dims(data), config, generator)
        loss = cls(config, seed=0, device="cpu").cost_loss() if agent == "oril" else adversarial_cost_loss
        cost.train(loss, data, generator, Logger(f"/tmp/cost-probe/{agent}", quiet=True), updates, agent)
        report(agent, cost, pairs, still)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 10_000, sys.argv[2] if len(sys.argv) > 2 else "halfcheetah-mixed")
