"""Learned costs: the cost network and the agents that hand a reward made from it to the COMBO learner.

The reward forms and the absorbing state follow ``docs/ALGORITHMS.md`` ("From cost to reward")."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from baselines.combo import ComboConfig, ModelBasedAgent
from baselines.common import sample_rows, to_tensors
from offirl_bench.config import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE
from offirl_bench.data import OfflineData
from offirl_bench.logger import Logger
from offirl_bench.nn import fused_adam, mlp


class CostNetwork(nn.Module):
    """``c(s, a) in (0, 1)``: an MLP on ``concat(s, a)`` with a sigmoid (``logits`` gives the pre-sigmoid value)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layers: int):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden, layers)

    def logits(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The cost before the sigmoid, shape ``(batch,)``."""
        return self.net(torch.cat([obs, action], -1)).squeeze(-1).float()

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(obs, action))


RewardForm = Literal["minus_cost", "gail", "airl"]
ABSORBING_COST_CAP = 0.999
"""The absorbing state's cost is kept within ``[1 - cap, cap]`` for the log forms, so their rewards stay finite."""


def reward_from_logits(z: torch.Tensor, form: RewardForm) -> torch.Tensor:
    """The learner's reward for cost logits ``z`` (``c = sigmoid(z)``), computed stably from the logits."""
    if form == "minus_cost":
        return -torch.sigmoid(z)
    if form == "gail":
        return F.softplus(-z)
    return -z


def absorbing_reward(absorbing_cost: float, form: RewardForm) -> float:
    """The per-step reward of the absorbing state after a termination: ``form`` at ``c = absorbing_cost``."""
    if form == "minus_cost":
        return -absorbing_cost
    c = min(max(absorbing_cost, 1 - ABSORBING_COST_CAP), ABSORBING_COST_CAP)
    return reward_from_logits(torch.tensor(math.log(c / (1 - c))), form).item()


@dataclass
class LearnedCostConfig(ComboConfig):
    """The COMBO learner plus a cost classifier learned once before it."""

    cost_hidden: int = 32
    """Units per hidden layer of the cost network."""
    cost_layers: int = 2
    """Hidden layers of the cost network."""
    cost_lr: float = 1e-4
    """Learning rate of the cost network."""
    cost_batch_size: int = 512
    """Expert and exploratory transitions per cost update (each)."""
    cost_updates: int = 10_000
    """Cost-network updates before the learner starts."""
    absorbing_cost: float = 1.0
    """Cost per step of the absorbing state after a termination (DAC-style): with 0, the learner maximises plain
    ``-c`` and, since every cost is positive, learns to end episodes early (measured: CAMERON on hopper-mixed fell
    within 10 steps); 1 makes a termination cost as much as staying maximally non-expert forever."""
    reward_form: RewardForm = "minus_cost"
    """How the cost ``c = sigmoid(z)`` becomes the learner's reward: ``minus_cost`` (``-c``), ``gail`` (``-log c``,
    the paper's GAIL-form regulariser), or ``airl`` (the logit ``log(1 - c) - log c = -z``). The absorbing state's
    reward is the same form at ``c = absorbing_cost`` (capped at 0.999, so the logit stays finite)."""

    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(("cost_hidden", "cost_layers", "cost_batch_size"), AT_LEAST_ONE),
        "cost_updates": NON_NEGATIVE,
        "cost_lr": POSITIVE,
        "absorbing_cost": NON_NEGATIVE,
    }


class LearnedCostAgent(ModelBasedAgent):
    """A model-based agent whose reward is ``-c(s, a)`` for a cost learned from the data, never from rewards."""

    uses_true_reward = False

    def build(self, dims: dict) -> None:
        """The actor and the cost network."""
        super().build(dims)
        self.cost_net = CostNetwork(
            dims["obs_dim"], dims["act_dim"], self.config.cost_hidden, self.config.cost_layers
        ).to(self.device)

    def modules(self) -> dict:
        """The actor and the cost network."""
        return {"actor": self.actor, "cost": self.cost_net}

    def reward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The cost's reward (``reward_form``), computed when the batch is drawn, plus the absorbing state's
        discounted reward on terminations."""
        gamma = self.config.gamma
        with torch.no_grad():
            absorbing = (
                batch["done"]
                * gamma
                / (1 - gamma)
                * absorbing_reward(self.config.absorbing_cost, self.config.reward_form)
            )
            z = self.cost_net.logits(batch["obs"], batch["action"])
            return reward_from_logits(z, self.config.reward_form) + absorbing

    @torch.no_grad()
    def cost(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The learned cost of a batch of state-action pairs, in [0, 1]."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        action_t = torch.as_tensor(np.asarray(action, dtype=np.float32), device=self.device)
        return self.cost_net(obs_t, action_t).cpu().numpy()

    def checkpoint_extras(self) -> dict:
        """The cost network, so a resumed run does not learn it again."""
        return {"cost": self.cost_net.state_dict()}

    def prepare_reward(self, data: OfflineData, logger: Logger, checkpoint: dict | None) -> None:
        """Learn the cost (or restore it from the checkpoint)."""
        if checkpoint is not None:
            with logger.restoring():
                self.cost_net.load_state_dict(checkpoint["cost"])
            return
        keys = ("obs", "action", "timestep")
        expert = to_tensors(data.expert, self.device, keys)
        exploratory = to_tensors(data.exploratory, self.device, keys)
        optimiser = fused_adam(self.cost_net.parameters(), self.config.cost_lr)
        generator = self.learner.generator
        bar = logger.progress(self.config.cost_updates, f"{type(self).__name__} cost")
        for update in range(1, self.config.cost_updates + 1):
            with self.learner.sac.autocast():
                loss = self.cost_loss(
                    sample_rows(expert, self.config.cost_batch_size, generator),
                    sample_rows(exploratory, self.config.cost_batch_size, generator),
                )
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            if update % self.config.log_every == 0:
                logger.log(update, {"cost_loss": loss.item()}, section="cost")
            bar.update(1)
        bar.close()

    def cost_loss(self, expert: dict, exploratory: dict) -> torch.Tensor:
        """The classifier's loss on one expert and one exploratory batch."""
        raise NotImplementedError
