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
    """TGR: the COMBO learner's fields plus the time-guided classifier's.

    TGR's ``standard`` budget also decays the actor's learning rate along a half cosine to 0 at the last update
    (``learner.actor_lr_decay=cosine``), as ORIL's does (:class:`~baselines.oril.ORILConfig`); CAMERON keeps the
    constant rate. Why (hopper-mixed, standard budget otherwise, seeds 0 / 1 / 2;
    ``leaderboard/diagnostics/README.md``, ``actor-cosine/``): final 89.9 / 101.7 / 50.4 (mean 80.6) against 19.6 /
    67.8 / 21.0 (mean 36.2) at the constant rate, higher on every seed; mean of the last five curve points 53.5 /
    62.2 / 29.8 (48.5) against 37.5 / 43.8 / 33.6 (38.3); no final policy falls before 387 steps on any episode.
    Seed 0 was run first and seeds 1 and 2 under a rule written before they started (adopt if the mean final reaches
    40, the last-five mean the constant rate's 38.3, and no seed's final policy falls within 50 steps on most
    episodes). The gain is all at the end: over 5k-85k the curves' means are 21.8 / 24.1 / 14.7 against 35.8 / 20.3
    / 14.0, and over 90k-100k, where the rate is under 3% of its start, 70.5 / 89.8 / 42.6 against 45.8 / 54.4 /
    42.7. On CAMERON (seeds 0 and 1) the decay ended at 29.7 and 37.0 against 55.3 and 26.4 (last five 32.1 and 25.7
    against 57.2 and 53.3), so it is not the shared learner's setting. The records at the constant rate moved to
    ``leaderboard/diagnostics/tgr-constant-actor-lr/``.
    """

    t0: int = 50
    """Expert transitions before this timestep are labelled costly, like exploratory ones."""

    BUDGETS: ClassVar[dict] = {
        "smoke": {**ComboConfig.BUDGETS["smoke"], **COST_SMOKE},
        "standard": {**ComboConfig.BUDGETS["standard"], "learner.actor_lr_decay": "cosine"},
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
