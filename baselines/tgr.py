"""TGR (Konyushkova et al. 2020, unrefined): a time-guided cost classifier, then the COMBO learner on ``-c``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch.nn import functional as F

from baselines.combo import ComboConfig
from baselines.cost import LearnedCostAgent, LearnedCostConfig
from baselines.oril import COST_SMOKE
from offirl_bench.config import NON_NEGATIVE


@dataclass
class TGRConfig(LearnedCostConfig):
    """TGR: the COMBO learner's fields plus the time-guided classifier's."""

    t0: int = 50
    """Expert transitions before this timestep are labelled costly, like exploratory ones."""

    BUDGETS: ClassVar[dict] = {
        "smoke": {**ComboConfig.BUDGETS["smoke"], **COST_SMOKE},
        "standard": {**ComboConfig.BUDGETS["standard"]},
        "paper": {**ComboConfig.BUDGETS["paper"], "cost_updates": 100_000},
    }
    BOUNDS: ClassVar[dict] = {"t0": NON_NEGATIVE}


class TGR(LearnedCostAgent):
    """TGR: time-guided rewards, expert transitions after ``t0`` cheap, all else costly."""

    Config = TGRConfig

    def cost_loss(self, expert: dict, exploratory: dict) -> torch.Tensor:
        """Binary cross-entropy: label 1 for exploratory and early expert transitions, 0 for expert ones at
        ``t >= t0``."""
        z_expert = self.cost_net.logits(expert["obs"], expert["action"])
        z_explore = self.cost_net.logits(exploratory["obs"], exploratory["action"])
        expert_labels = (expert["timestep"] < self.config.t0).float()
        return F.binary_cross_entropy_with_logits(
            z_explore, torch.ones_like(z_explore)
        ) + F.binary_cross_entropy_with_logits(z_expert, expert_labels)
