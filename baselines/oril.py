"""ORIL (Zolna et al. 2020): a positive-unlabelled reward classifier, then the COMBO learner on its reward."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import torch
from torch.nn import functional as F

from baselines.combo import ComboConfig
from baselines.cost import CostFirstAgent, CostFirstConfig, CostLoss, CostNetwork
from offirl_bench.config import FRACTION

COST_SMOKE = {"cost_updates": 20, "cost_batch_size": 32, "cost_hidden": 8}


@dataclass
class ORILConfig(CostFirstConfig):
    """ORIL: the COMBO learner's fields plus the PU classifier's.

    ORIL's ``standard`` budget decays the actor's learning rate along a half cosine to 0 at the last update
    (``learner.actor_lr_decay=cosine``), as TGR's does; CAMERON keeps the constant rate. Why (hopper-mixed, standard
    budget otherwise, seeds 0 / 1 / 2; ``leaderboard/diagnostics/README.md``, ``actor-cosine/``): final 44.5 / 86.1
    / 52.3 (mean 60.9) against 59.7 / 30.4 / 29.7 (mean 39.9) at the constant rate; mean of the last five curve
    points 27.7 / 81.1 / 45.3 (51.4) against 41.1 / 44.4 / 42.7 (42.7); no final policy falls before 345 steps on
    any episode. Seed 0 (lower under the decay) was run first, and seeds 1 and 2 under a rule written before they
    ended (adopt if the mean final reaches 40, the last-five mean the constant rate's 42.7, and no seed's final
    policy falls within 50 steps on most episodes). On CAMERON (seeds 0 and 1) the decay ended at 29.7 and 37.0
    against 55.3 and 26.4 (last five 32.1 and 25.7 against 57.2 and 53.3), so it is not the shared learner's
    setting. The records at the constant rate moved to ``leaderboard/diagnostics/oril-constant-actor-lr/``.
    """

    phi: float = 0.5
    """Class prior of expert-like transitions among the exploratory ones."""
    non_negative: bool = True
    """Use the non-negative PU risk (Kiryo et al. 2017: clip the unlabelled-minus-positive term at 0). Without it
    the risk is unbounded below (measured on hopper-mixed: loss -333 after 10k updates) and the classifier
    saturates, cost exactly 1 on anything but the expert's own pairs, so a policy gets no signal off the data."""

    BUDGETS: ClassVar[dict] = {
        "smoke": {**ComboConfig.BUDGETS["smoke"], **COST_SMOKE},
        "standard": {**ComboConfig.BUDGETS["standard"], "learner.actor_lr_decay": "cosine"},
        "paper": {**ComboConfig.BUDGETS["paper"], "cost_updates": 100_000},
    }
    BOUNDS: ClassVar[dict] = {"phi": FRACTION}


def pu_risk(net: CostNetwork, expert: dict, exploratory: dict, phi: float, non_negative: bool) -> torch.Tensor:
    """``phi E_E[-log R] + E_b[-log(1-R)] - phi E_E[-log(1-R)]`` with ``R = 1 - c`` (optionally non-negative)."""
    z_expert = net.logits(expert["obs"], expert["action"])
    z_explore = net.logits(exploratory["obs"], exploratory["action"])
    expert_positive = F.softplus(z_expert).mean()  # -log R on expert data
    expert_negative = F.softplus(-z_expert).mean()  # -log(1 - R) on expert data
    unlabelled_negative = F.softplus(-z_explore).mean()  # -log(1 - R) on exploratory data
    negative_risk = unlabelled_negative - phi * expert_negative
    if non_negative:
        negative_risk = torch.clamp(negative_risk, min=0.0)
    return phi * expert_positive + negative_risk


class ORIL(CostFirstAgent):
    """ORIL: positive-unlabelled reward learning from expert and exploratory data."""

    Config = ORILConfig

    def cost_loss(self) -> CostLoss:
        """The classifier's loss: the PU risk at this config's ``phi`` and ``non_negative``."""
        return partial(pu_risk, phi=self.config.phi, non_negative=self.config.non_negative)
