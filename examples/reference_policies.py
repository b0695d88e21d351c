"""Two sanity-check agents: uniform random actions (scores about 0) and a replay of the expert
behaviour policy the datasets were collected with (scores about 100).

    offirl-bench eval --agent examples/reference_policies.py:RandomActions --task hopper-mixed
    offirl-bench eval --agent examples/reference_policies.py:ExpertReplay --task hopper-mixed

Neither learns anything; they check the normalisation and the evaluation protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from offirl_bench.dataset_builder import load_recipes, suite_datasets_dir
from offirl_bench.nn import load_actor


@dataclass
class NoConfig:
    """These agents have no hyper-parameters."""

    BUDGETS: ClassVar[dict] = {"smoke": {}, "standard": {}, "paper": {}}


class _Stateless:
    Config = NoConfig
    uses_true_reward = False

    def __init__(self, config: NoConfig, *, seed: int = 0, device: str = "cpu"):
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def save(self, path: Path) -> None:
        """Nothing is learned; the file only records the seed."""
        Path(path).write_text(str(self.seed))

    @classmethod
    def load(cls, path: Path, device: str = "cpu"):
        """Rebuild from the recorded seed."""
        return cls(NoConfig(), seed=int(Path(path).read_text()))


class RandomActions(_Stateless):
    """Uniform random actions within the bounds."""

    def fit(self, data, *, logger) -> None:
        """Remember the action bounds."""
        self.low, self.high = data.action_low, data.action_high

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Uniform actions, one per observation."""
        return self.rng.uniform(self.low, self.high, size=(len(obs), len(self.low))).astype(np.float32)


class ExpertReplay(_Stateless):
    """The expert checkpoint of the task's dataset recipe, acting deterministically."""

    def fit(self, data, *, logger) -> None:
        """Load the expert actor named by the recipe of the data's environment."""
        expert = next(r for r in load_recipes().values() if r.env_id == data.env_id and r.kind == "expert")
        self.actor_path = suite_datasets_dir() / expert.policy
        self.actor, _ = load_actor(self.actor_path)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The expert's deterministic action."""
        with torch.no_grad():
            return self.actor.deterministic(torch.as_tensor(np.asarray(obs, dtype=np.float32))).numpy()

    def save(self, path: Path) -> None:
        """The path of the replayed checkpoint."""
        Path(path).write_text(str(self.actor_path))

    @classmethod
    def load(cls, path: Path, device: str = "cpu"):
        """Replay the checkpoint named in the file."""
        agent = cls(NoConfig())
        agent.actor_path = Path(Path(path).read_text())
        agent.actor, _ = load_actor(agent.actor_path)
        return agent
