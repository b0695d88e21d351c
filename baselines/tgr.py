"""TGR (Konyushkova et al. 2020, unrefined): a time-guided cost classifier, then the COMBO learner on its reward."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import torch
from torch.nn import functional as F

from baselines.combo import ComboConfig
from baselines.cost import CostFirstAgent, CostFirstConfig, CostLoss, CostNetwork
from baselines.oril import COST_SMOKE
from offirl_bench.config import NON_NEGATIVE


@dataclass
class TGRConfig(CostFirstConfig):
    """TGR: the COMBO learner's fields plus the time-guided classifier's."""

    t0: int = 50
    """Expert transitions before this timestep are labelled costly, like exploratory ones."""

    BUDGETS: ClassVar[dict] = {
        "smoke": {**ComboConfig.BUDGETS["smoke"], **COST_SMOKE},
        "standard": {**ComboConfig.BUDGETS["standard"]},
        "paper": {**ComboConfig.BUDGETS["paper"], "cost_updates": 100_000},
    }
    BOUNDS: ClassVar[dict] = {"t0": NON_NEGATIVE}


def time_guided_loss(net: CostNetwork, expert: dict, exploratory: dict, t0: int) -> torch.Tensor:
    """Binary cross-entropy: label 1 (costly) for exploratory and early expert transitions, 0 for expert ones at
    ``t >= t0``."""
    z_expert = net.logits(expert["obs"], expert["action"])
    z_explore = net.logits(exploratory["obs"], exploratory["action"])
    expert_labels = (expert["timestep"] < t0).float()
    exploratory_term = F.binary_cross_entropy_with_logits(z_explore, torch.ones_like(z_explore))
    return exploratory_term + F.binary_cross_entropy_with_logits(z_expert, expert_labels)


class TGR(CostFirstAgent):
    """TGR: time-guided rewards, expert transitions after ``t0`` cheap, all else costly."""

    Config = TGRConfig

    def cost_loss(self) -> CostLoss:
        """The classifier's loss: time-guided labels at this config's ``t0``."""
        return partial(time_guided_loss, t0=self.config.t0)
