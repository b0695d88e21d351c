"""CAMERON (paper Section 5.1, Algorithm 2 and the appendix's steps 1 to 6).

Each iteration: Idle updates for ``gamma`` and ``eta``; policy rollouts in the
learned model into the COMBO buffer; rollouts from states resampled by
``E_gamma`` (``mu_Rollout``) and samples of ``mu_Idle``; the cost replay buffer
filled from ``mu_Idle``, ``mu_Rollout`` and ``mu_D`` in proportions ``f_A, f_B,
f_D``; cost (discriminator) updates, expert pairs labelled cheap; and COMBO
updates on the reward ``-c``. The leaderboard scores the final policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
from torch.nn import functional as F

from baselines.combo import ComboConfig
from baselines.common import sample_rows, to_tensors
from baselines.cost import LearnedCostAgent, LearnedCostConfig
from baselines.idle import IdleConfig, idle_batch, make_idle
from offirl_bench.buffer import RingBuffer
from offirl_bench.config import AT_LEAST_ONE, DISCOUNT, NON_NEGATIVE
from offirl_bench.data import OfflineData
from offirl_bench.logger import Logger
from offirl_bench.nn import fused_adam

SOURCES = ("f_A", "f_B", "f_D")


@dataclass
class CameronConfig(LearnedCostConfig):
    """CAMERON: the COMBO learner, two Idle learners and the adversarial cost.

    ``updates`` (the learner's total) is spread evenly over ``iterations``;
    ``cost_updates`` and ``cost_batch_size`` are per iteration.
    """

    iterations: int = 40
    """Outer iterations (paper: 1500)."""
    eta: float = 0.9
    """Discount of the second Idle learner (the first uses ``gamma``)."""
    idle_updates: int = 1_000
    """Idle updates per discount per iteration."""
    idle: IdleConfig = field(default_factory=IdleConfig)
    """Both Idle learners (``idle.lr``, ``idle.generator_loss``, ...; their discounts are ``gamma`` and ``eta``)."""
    resample_pool: int = 4_096
    """Pairs of ``D`` resampled by ``E_gamma`` odds for the ``mu_Rollout`` starts."""
    resampled_rollouts: int = 128
    """``mu_Rollout`` rollouts per iteration."""
    cost_samples: int = 4_096
    """Policy-like pairs added to the cost replay buffer per iteration."""
    cost_buffer_size: int = 50_000
    """Capacity of the cost replay buffer."""
    f_A: float = 1 / 3
    """Share of ``mu_Idle`` samples in the cost buffer."""
    f_B: float = 1 / 3
    """Share of ``mu_Rollout`` samples in the cost buffer."""
    f_D: float = 1 / 3
    """Share of exploratory pairs (``mu_D``) in the cost buffer."""

    BUDGETS: ClassVar[dict] = {
        "smoke": {
            **ComboConfig.BUDGETS["smoke"],
            "iterations": 3,
            "updates": 30,
            "idle_updates": 5,
            "idle.hidden": 8,
            "idle.batch_size": 16,
            "resample_pool": 64,
            "resampled_rollouts": 8,
            "cost_samples": 64,
            "cost_updates": 3,
            "cost_batch_size": 32,
            "cost_hidden": 8,
            "rollout_every": 0,
        },
        "standard": {
            **ComboConfig.BUDGETS["standard"],
            "cost_updates": 25,
            "rollout_batch": 128,
            "rollout_every": 0,
            "rollout_retain": 20,
        },
        "paper": {
            **ComboConfig.BUDGETS["paper"],
            "iterations": 1500,
            "updates": 750_000,
            "cost_updates": 25,
            "rollout_batch": 128,
            "rollout_every": 0,
            "rollout_retain": 20,
        },
    }
    ABLATIONS: ClassVar[dict] = {"the future-state sources (paper Section 6.3)": SOURCES}
    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(
            (
                "iterations",
                "resample_pool",
                "resampled_rollouts",
                "cost_samples",
                "cost_buffer_size",
            ),
            AT_LEAST_ONE,
        ),
        "idle_updates": NON_NEGATIVE,
        "eta": DISCOUNT,
        "f_A": NON_NEGATIVE,
        "f_B": NON_NEGATIVE,
        "f_D": NON_NEGATIVE,
    }


class CAMERON(LearnedCostAgent):
    """CAMERON: offline IRL with Idle-estimated future states and an adversarial cost (the paper's agent)."""

    Config = CameronConfig

    def prepare_reward(self, data: OfflineData, logger: Logger, checkpoint: dict | None) -> None:
        """Build the two Idle learners, the cost optimiser and the cost replay buffer (restored when resuming)."""
        real = self.learner.real
        self.idle = {
            name: make_idle(real, discount, self.config.idle)
            for name, discount in (("gamma", self.config.gamma), ("eta", self.config.eta))
        }
        self.cost_opt = fused_adam(self.cost_net.parameters(), self.config.cost_lr)
        self.starts = torch.as_tensor(data.all().episode_starts, device=self.device)
        self.exploratory = to_tensors(data.exploratory, self.device, ("obs", "action"))
        self.expert = to_tensors(data.expert, self.device, ("obs", "action"))
        shapes = {"obs": (data.obs_dim,), "action": (data.act_dim,)}
        self.cost_buffer = RingBuffer(self.config.cost_buffer_size, shapes, self.device)
        self.iteration = 0
        if checkpoint is not None:
            with logger.restoring():
                self._restore(checkpoint)

    def policy_sample(self, states: torch.Tensor) -> torch.Tensor:
        """Actions of the current policy (sampled), for Idle's targets."""
        with torch.no_grad():
            return self.learner.sac.actor.sample(states)[0]

    def train_policy(self, logger: Logger) -> None:
        """The outer loop: paper appendix steps 1 to 6, once per iteration."""
        per_iteration = max(1, self.config.updates // self.config.iterations)
        bar = logger.progress(self.config.iterations, "CAMERON", initial=self.iteration)
        while self.iteration < self.config.iterations:
            metrics = self._idle_step()  # step 1
            self.learner.rollout(self.learner.random_states(self.config.rollout_batch))  # step 2
            self._fill_cost_buffer(self._mu_idle(), self._mu_rollout())  # steps 3 and 4
            metrics["cost_loss"] = self._cost_step()  # step 5
            for _ in range(per_iteration):  # step 6
                learner_metrics = self.learner.update(self.reward)
            self.iteration += 1
            logger.log(
                self.learner.updates,
                {**{k: float(v) for k, v in metrics.items()}, **{k: v.item() for k, v in learner_metrics.items()}},
            )
            self.save_checkpoint(logger)
            bar.update(1)
        bar.close()

    def _idle_step(self) -> dict:
        metrics = {}
        for name, idle in self.idle.items():
            for _ in range(self.config.idle_updates):
                out = idle.update(
                    idle_batch(self.learner.real, self.config.idle.batch_size, self.learner.generator),
                    self.policy_sample,
                    self.learner.generator,
                )
            metrics.update({f"idle_{name}_{k}": v.item() for k, v in out.items()})
        return metrics

    @torch.no_grad()
    def _mu_idle(self) -> dict[str, torch.Tensor]:
        """``s0`` from episode starts, ``(s, a) ~ G_gamma(s0)``, ``(s+, a+) ~ G_eta(s)``."""
        g = self.learner.generator
        idx = torch.randint(len(self.starts), (self.config.cost_samples,), generator=g, device=self.device)
        s, _ = self.idle["gamma"].generate(self.starts[idx], g)
        s_plus, a_plus = self.idle["eta"].generate(s, g)
        return {"obs": s_plus, "action": a_plus}

    @torch.no_grad()
    def _mu_rollout(self) -> dict[str, torch.Tensor]:
        """Rollouts from ``D`` pairs resampled by ``E_gamma`` odds; pairs picked with a uniform rollout and a
        truncated geometric(``eta``) step index."""
        g, real = self.learner.generator, self.learner.real
        pool = torch.randint(len(real["obs"]), (self.config.resample_pool,), generator=g, device=self.device)
        s0 = self.starts[torch.randint(len(self.starts), (len(pool),), generator=g, device=self.device)]
        a0 = self.policy_sample(s0) if self.config.idle.condition == "state_action" else None
        log_odds = self.idle["gamma"].log_ratio(s0, real["obs"][pool], real["action"][pool], a0)
        picked = torch.multinomial(
            torch.softmax(log_odds, 0), self.config.resampled_rollouts, replacement=True, generator=g
        )
        rows = self.learner.simulate(real["obs"][pool[picked]], self.config.rollout_horizon)
        weights = self.config.eta ** rows["t"]
        chosen = torch.multinomial(weights / weights.sum(), self.config.cost_samples, replacement=True, generator=g)
        return {"obs": rows["obs"][chosen], "action": rows["action"][chosen]}

    def _fill_cost_buffer(self, idle_pairs: dict, rollout_pairs: dict) -> None:
        """Add ``cost_samples`` policy-like pairs mixed by ``f_A, f_B, f_D``; the oldest leave once full."""
        shares = torch.tensor([getattr(self.config, f) for f in SOURCES], dtype=torch.float64)
        counts = torch.round(shares / shares.sum() * self.config.cost_samples).long().tolist()
        g = self.learner.generator
        sources = (idle_pairs, rollout_pairs, self.exploratory)
        for count, source in zip(counts, sources):
            if count:
                self.cost_buffer.add(sample_rows(source, count, g))

    def _cost_step(self) -> float:
        """``cost_updates`` updates of ``-mean_Dcost log c - mean_DE log(1 - c)``."""
        g = self.learner.generator
        for _ in range(self.config.cost_updates):
            policy = self.cost_buffer.sample(self.config.cost_batch_size, g)
            expert = sample_rows(self.expert, self.config.cost_batch_size, g)
            with self.learner.sac.autocast():
                z_policy = self.cost_net.logits(policy["obs"], policy["action"])
                z_expert = self.cost_net.logits(expert["obs"], expert["action"])
            loss = F.softplus(-z_policy).mean() + F.softplus(z_expert).mean()
            self.cost_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.cost_opt.step()
        return loss.item()

    def checkpoint_extras(self) -> dict:
        """Idle learners, cost network and optimiser, cost buffer and the iteration count."""
        return {
            "cost": self.cost_net.state_dict(),
            "cost_opt": self.cost_opt.state_dict(),
            "idle": {n: i.state_dict() for n, i in self.idle.items()},
            "cost_buffer": self.cost_buffer.state_dict(),
            "iteration": self.iteration,
        }

    def _restore(self, checkpoint: dict) -> None:
        self.cost_net.load_state_dict(checkpoint["cost"])
        self.cost_opt.load_state_dict(checkpoint["cost_opt"])
        for name, idle in self.idle.items():
            idle.load_state_dict(checkpoint["idle"][name])
        self.cost_buffer.load_state_dict(checkpoint["cost_buffer"])
        self.iteration = checkpoint["iteration"]

    def run_extras(self) -> dict:
        """The learner's extras plus the iteration count."""
        return {**super().run_extras(), "iterations": self.iteration}
