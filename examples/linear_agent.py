"""A complete user agent in a file of its own: a linear policy fitted to the expert by ridge regression.

Run it with::

    offirl-bench eval --agent examples/linear_agent.py:LinearAgent --task hopper-mixed

It needs nothing from the suite but the data it is handed: one class and one config.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np


@dataclass
class LinearConfig:
    """Hyper-parameters of the linear policy."""

    ridge: float = 1e-3
    """L2 penalty of the least-squares fit."""

    BUDGETS: ClassVar[dict] = {"smoke": {}, "standard": {}, "paper": {}}


class LinearAgent:
    """Linear behaviour cloning: actions = [obs, 1] @ W, fitted on the expert demonstrations."""

    Config = LinearConfig
    uses_true_reward = False

    def __init__(self, config: LinearConfig, *, seed: int = 0, device: str = "cpu"):
        self.config = config
        self.weights: np.ndarray | None = None
        self.low = self.high = None

    def fit(self, data, *, logger) -> None:
        """Solve the ridge regression in closed form and log its training error."""
        x = np.hstack([data.expert.obs, np.ones((len(data.expert), 1), dtype=np.float32)]).astype(np.float64)
        y = data.expert.action.astype(np.float64)
        gram = x.T @ x + self.config.ridge * np.eye(x.shape[1])
        self.weights = np.linalg.solve(gram, x.T @ y)
        self.low, self.high = data.action_low, data.action_high
        logger.log(0, {"mse": float(np.mean((x @ self.weights - y) ** 2))})

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Linear actions, clipped to the action bounds."""
        x = np.hstack([obs, np.ones((len(obs), 1))])
        return np.clip(x @ self.weights, self.low, self.high).astype(np.float32)

    def save(self, path: Path) -> None:
        """Weights and bounds in one .npz file."""
        with open(path, "wb") as f:
            np.savez(f, weights=self.weights, low=self.low, high=self.high, ridge=self.config.ridge)

    @classmethod
    def load(cls, path: Path, device: str = "cpu") -> LinearAgent:
        """Read what :meth:`save` wrote."""
        blob = np.load(path)
        agent = cls(LinearConfig(ridge=float(blob["ridge"])))
        agent.weights, agent.low, agent.high = blob["weights"], blob["low"], blob["high"]
        return agent
