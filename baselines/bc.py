"""Behaviour cloning on the expert demonstrations only (the paper's BC)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from baselines.common import TorchAgent, actor_for, data_dims, sample_rows, to_tensors
from offirl_bench.config import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE
from offirl_bench.data import OfflineData
from offirl_bench.logger import Logger
from offirl_bench.nn import descend, fused_adam


@dataclass
class BCConfig:
    """Behaviour cloning hyper-parameters."""

    hidden: int = 256
    """Units per hidden layer of the actor."""
    layers: int = 2
    """Hidden layers of the actor."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 256
    """Expert transitions per update."""
    updates: int = 20_000
    """Gradient updates in all."""
    log_every: int = 500
    """Updates between metric rows."""
    checkpoint_every: int = 5_000
    """Updates between resumable checkpoints."""
    eval_every: int = 2_000
    """Updates between learning-curve points (the suite's evaluator on the task's protocol; 0: none)."""

    BUDGETS: ClassVar[dict] = {
        "smoke": {"updates": 60, "hidden": 32, "log_every": 20, "checkpoint_every": 30, "eval_every": 0},
        "standard": {},
        "paper": {"hidden": 64, "layers": 3, "lr": 1e-4, "batch_size": 512, "updates": 100_000, "eval_every": 10_000},
    }
    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(("hidden", "layers", "batch_size", "log_every", "checkpoint_every"), AT_LEAST_ONE),
        "updates": NON_NEGATIVE,
        "eval_every": NON_NEGATIVE,
        "lr": POSITIVE,
    }


class BC(TorchAgent):
    """Behaviour cloning: the squashed-Gaussian actor's mean regressed on expert actions."""

    Config = BCConfig

    def build(self, dims: dict, generator: torch.Generator) -> None:
        """The actor, sized from the data, and its optimiser."""
        self.actor = actor_for(dims, self.config.hidden, self.config.layers, generator)
        self.optimiser = fused_adam(self.actor.parameters(), self.config.lr)

    def modules(self) -> dict:
        """Only the actor is saved."""
        return {"actor": self.actor}

    def fit(self, data: OfflineData, *, logger: Logger) -> None:
        """Mean-squared error between the deterministic action and the expert's, on ``D_E``."""
        self.dims, self.generator, self.updates = data_dims(data), self.make_generator(), 0
        self.build(self.dims, self.generator)
        expert = to_tensors(data.expert, self.device, keys=("obs", "action"))
        self.resume(logger)
        bar = logger.progress(self.config.updates, "BC", initial=self.updates)
        while self.updates < self.config.updates:
            batch = sample_rows(expert, self.config.batch_size, self.generator)
            bc_loss = (self.actor.deterministic(batch["obs"]) - batch["action"]).pow(2).mean()
            descend(self.optimiser, bc_loss)
            self.updates += 1
            if self.updates % self.config.log_every == 0:
                logger.log(self.updates, {"bc_loss": bc_loss.item()})
            if self.updates % self.config.checkpoint_every == 0:
                logger.save_checkpoint(self.state_dict())
            bar.update(1)
        bar.close()

    def run_extras(self) -> dict:
        """The update count."""
        return {"updates": self.updates}

    def state_dict(self) -> dict:
        """What resumes training: the actor, its optimiser, the generator and the update count."""
        return {
            "actor": self.actor.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "generator": self.generator.get_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.actor.load_state_dict(state["actor"])
        self.optimiser.load_state_dict(state["optimiser"])
        self.generator.set_state(state["generator"])
        self.updates = state["updates"]
