"""CAMERON (paper Section 5.1, Algorithm 2 and the appendix's steps 1 to 6).

Each iteration: Idle updates for ``gamma`` and ``eta`` (one learner for both
when they learn one discount under ``idle.compose_from``); policy rollouts in
the learned model into the COMBO buffer; rollouts from states resampled by
``E_gamma``, one per episode start drawn (``mu_Rollout``), and samples of
``mu_Idle``; the cost replay buffer filled from ``mu_Idle``, ``mu_Rollout`` and
``mu_D`` in proportions ``f_A, f_B, f_D``; cost (discriminator) updates, expert
pairs labelled cheap; and COMBO updates on the reward ``-c``. The leaderboard
scores the final policy."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
from torch.nn import functional as F

from baselines.combo import ComboConfig
from baselines.common import sample_rows, to_tensors
from baselines.cost import CostNetwork, LearnedCost, LearnedCostAgent, LearnedCostConfig
from baselines.idle import IdleConfig, learned_discount, make_idle
from offirl_bench.buffer import RingBuffer
from offirl_bench.config import AT_LEAST_ONE, DISCOUNT, NON_NEGATIVE
from offirl_bench.data import OfflineData
from offirl_bench.logger import Logger

SOURCES = ("f_A", "f_B", "f_D")


@dataclass
class CameronConfig(LearnedCostConfig):
    """CAMERON: the COMBO learner, two Idle learners and the adversarial cost.

    ``updates`` (the learner's total) is spread evenly over ``iterations``.

    Model rollouts: the ``paper`` budget keeps the appendix's step 2, 128 rollouts per iteration of 500 updates
    (``learner.rollout_every=0``). The ``standard`` budget has 40 iterations of 2500 updates, where that step would
    refresh the model half of every critic batch by 640 rows per 2500 updates from a buffer of 12.8k; it takes the
    learner's own schedule instead (COMBO's: 2000 rollouts every 250 updates, as ORIL and TGR have), so that CAMERON
    differs from ORIL and TGR in its cost and their decayed actor rate (:class:`~baselines.oril.ORILConfig`,
    :class:`~baselines.tgr.TGRConfig`). Issue 12, session 15, hopper-mixed: with the per-iteration step, final
    scores 59.9 / 30.7 / 17.1 (seeds 0-2), means of the last five curve points 40.6 / 33.1 / 33.7; on the learner's
    schedule, seed 0: final 86.0, last five 94.4, every final episode 715-1000 steps
    (``leaderboard/diagnostics/cameron-learner-rollouts``, on a Hopper build that is not the manifest's). The same
    run without the Idle sources (``f_A=0 f_B=0``) scored 87.3, last five 101.8: at one seed, Idle's samples do not
    help the cost. Sessions 16-17, on the manifest's (portable) data, the learner's schedule: final 55.3 / 26.4 /
    106.6 (seeds 0-2, mean 62.8), best 95.3 / 103.0 / 106.6, every curve swinging between the expert's level and
    0-30 after 50k updates (``leaderboard/results/hopper-mixed/cameron``).

    CAMERON keeps the constant actor rate: under ORIL's and TGR's cosine decay (``learner.actor_lr_decay=cosine``)
    its seeds 0 and 1 ended at 29.7 and 37.0 against 55.3 and 26.4, last five 32.1 and 25.7 against 57.2 and 53.3,
    every final episode falling at 284-428 steps (``leaderboard/diagnostics/README.md``, ``actor-cosine/``). The
    rule written before they ended (adopt if the three seeds' mean final and last-five mean reach the constant
    rate's 62.7 and 63.2) would need a third seed above 121, so it is decided without one.

    On HalfCheetah the ``standard`` budget changes the cost (``ENV_BUDGETS``, as the paper sets beta per
    environment): a warm-up of 10k cost updates, 125 cost updates per iteration (5% of the learner's, where the
    paper's 25 per 500 is 5% too and the standard's 25 per 2500 is 1%), the logit reward and the centred reward.
    HalfCheetah never terminates, so the cost is the learner's whole signal; with the paper's cost the standard run
    ended at 10.3, its cost near 0.5 on the policy's states for 55k updates and the policy standing still. Issue 12,
    session 39, halfcheetah-mixed, the four fields together: seeds 0 and 1 ended at 69.6 and 47.4, last five 56.5
    and 56.1 (rule written before the runs: both above 25.7, mean 40, last-five mean 30); seed 2, run after the
    adoption (session 40), ended at 75.0, last five 71.2, so the row is 64.0 over three seeds. One or two of them alone
    did not: warm-up and logit 10.0, 5x cost updates and logit 25.7 (``leaderboard/diagnostics/README.md``,
    ``cameron-centred/``, ``cost-warmup/``, ``cameron-cost-updates/``). The centring is part of the gain: seed 0
    with the other three fields and no centring ended at 17.0, last five 13.3, its cost on the policy's states at
    0.81-1.00 to 100k (session 40; the ablation's rule: within 10 of 69.6 and 56.5 would have cleared it). The
    warm-up is not: seed 0 without it ended at 59.6, last five 56.8 (session 42, ``cameron-no-warmup/``, by the
    same rule); the setting keeps it until a second seed confirms this. Hopper
    keeps the paper's cost, where its absorbing state's cost carries the signal (62.7 over three seeds).
    """

    iterations: int = 40
    """Outer iterations (paper: 1500)."""
    eta: float = 0.9
    """Discount of the second Idle learner (the first uses ``gamma``)."""
    idle_updates: int = 1_000
    """Idle updates per discount per iteration."""
    cost_updates_per_iteration: int = 25
    """Cost (discriminator) updates per iteration (paper: 25)."""
    cost_warmup_updates: int = 0
    """Updates of the adversarial cost on ``D_E`` against the exploratory data before the first iteration, as ORIL
    and TGR learn theirs, so that the learner's first updates already read a cost that tells the expert apart; 0:
    none (the paper)."""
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
            "cost_updates_per_iteration": 3,
            "cost_batch_size": 32,
            "cost_hidden": 8,
            "learner.rollout_every": 0,
        },
        "standard": ComboConfig.BUDGETS["standard"],
        "paper": {
            **ComboConfig.BUDGETS["paper"],
            "iterations": 1500,
            "updates": 750_000,
            "learner.rollout_batch": 128,
            "learner.rollout_every": 0,
            "learner.rollout_retain": 20,
        },
    }
    ENV_BUDGETS: ClassVar[dict] = {
        "standard": {
            **ComboConfig.ENV_BUDGETS["standard"],
            "HalfCheetah": {
                "cost_warmup_updates": 10_000,
                "cost_updates_per_iteration": 125,
                "reward_form": "airl",
                "centre_reward": True,
            },
        }
    }
    ABLATIONS: ClassVar[dict] = {"the future-state sources (paper Section 6.3)": SOURCES}
    ADDED_DEFAULTS: ClassVar[dict] = {**LearnedCostConfig.ADDED_DEFAULTS, "cost_warmup_updates": 0}
    """Fields added after runs were recorded, at the defaults that are the code before them."""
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
        **dict.fromkeys(("idle_updates", "cost_updates_per_iteration", "cost_warmup_updates"), NON_NEGATIVE),
        "eta": DISCOUNT,
        "f_A": NON_NEGATIVE,
        "f_B": NON_NEGATIVE,
        "f_D": NON_NEGATIVE,
    }


def adversarial_cost_loss(net: CostNetwork, expert: dict, policy: dict) -> torch.Tensor:
    """``-mean_Dcost log c - mean_DE log(1 - c)``: policy-like pairs costly, expert pairs cheap."""
    z_policy = net.logits(policy["obs"], policy["action"])
    z_expert = net.logits(expert["obs"], expert["action"])
    return F.softplus(-z_policy).mean() + F.softplus(z_expert).mean()


class CAMERON(LearnedCostAgent):
    """CAMERON: offline IRL with Idle-estimated future states and an adversarial cost (the paper's agent)."""

    Config = CameronConfig

    def fit(self, data: OfflineData, *, logger: Logger) -> None:
        """Algorithm 2 (``docs/ALGORITHMS.md``, "CAMERON"): the dynamics ensemble and the learner, two Idle
        learners (``gamma``, ``eta``), the cost and its replay buffer; the cost's warm-up against the exploratory
        data, if it has updates; then, each iteration, the appendix's steps 1 to 6."""
        self.generator = self.start_learner(data, logger, with_reward=False)
        self.learned_cost = LearnedCost(self.dims, self.config, self.generator)
        self.idle = {
            name: make_idle(
                self.learner.real,
                discount,
                self.config.idle,
                self.generator,
                self.learner.terminated,
                self.learner.expert_rows,
            )
            for name, discount in self.idle_learners().items()
        }
        shapes = {"obs": (data.obs_dim,), "action": (data.act_dim,)}
        self.cost_buffer = RingBuffer(self.config.cost_buffer_size, shapes, self.device)
        self.exploratory = to_tensors(data.exploratory, self.device, ("obs", "action"))
        self.expert = to_tensors(data.expert, self.device, ("obs", "action"))
        self.data = data
        self.iteration = 0
        if not self.resume(logger) and self.config.cost_warmup_updates:
            updates = self.config.cost_warmup_updates
            self.learned_cost.train(adversarial_cost_loss, data, self.generator, logger, updates, "CAMERON")
        per_iteration = max(1, self.config.updates // self.config.iterations)
        bar = logger.progress(self.config.iterations, "CAMERON", initial=self.iteration)
        while self.iteration < self.config.iterations:
            metrics = self.idle_step()  # 1. Idle for gamma and eta, on the current policy
            if not self.config.learner.rollout_every:
                self.learner.rollout()  # 2. policy rollouts in the model, into the COMBO buffer
            self.fill_cost_buffer(self.mu_idle(), self.mu_rollout())  # 3, 4. mu_Idle, mu_Rollout and mu_D
            metrics["cost_loss"] = self.cost_step()  # 5. the cost (discriminator)
            metrics.update(self.learner_step(per_iteration))  # 6. COMBO on the cost's reward
            self.iteration += 1
            logger.log(self.learner.updates, metrics)
            logger.save_checkpoint(self.state_dict())
            bar.update(1)
        bar.close()

    def idle_learners(self) -> dict[str, float]:
        """The Idle learners by name and the discount each samples: ``gamma`` and ``eta``, or ``gamma`` alone when
        both learn one discount (``idle.compose_from`` at or below ``eta``), which then composes to both."""
        gamma, eta = self.config.learner.gamma, self.config.eta
        if learned_discount(self.config.idle, gamma) == learned_discount(self.config.idle, eta):
            return {"gamma": max(gamma, eta)}
        return {"gamma": gamma, "eta": eta}

    def occupancy(self, name: str, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(s+, a+)`` of the current policy's occupancy of discount ``name`` (``gamma`` or ``eta``) from ``s``."""
        discount = {"gamma": self.config.learner.gamma, "eta": self.config.eta}[name]
        idle = self.idle.get(name, self.idle["gamma"])
        return idle.generate(s, self.generator, discount, self.policy_sample)

    def policy_sample(self, states: torch.Tensor) -> torch.Tensor:
        """Actions of the current policy (sampled), for Idle's targets."""
        with torch.no_grad():
            return self.learner.sac.actor.sample(states, self.generator)[0]

    def idle_step(self) -> dict[str, float]:
        """``idle_updates`` Idle updates per discount; the last update's metrics."""
        metrics = {}
        for name, idle in self.idle.items():
            for _ in range(self.config.idle_updates):
                batch = idle.batch(self.learner.real, self.generator)
                out = idle.update(batch, self.policy_sample, self.generator)
            metrics.update({f"idle_{name}_{k}": v.item() for k, v in out.items()})
        return metrics

    @torch.no_grad()
    def mu_idle(self) -> dict[str, torch.Tensor]:
        """``s0`` from episode starts, ``(s, a) ~ G_gamma(s0)``, ``(s+, a+) ~ G_eta(s)``."""
        g = self.generator
        idx = torch.randint(len(self.episode_starts), (self.config.cost_samples,), generator=g, device=self.device)
        s, _ = self.occupancy("gamma", self.episode_starts[idx])
        s_plus, a_plus = self.occupancy("eta", s)
        return {"obs": s_plus, "action": a_plus}

    @torch.no_grad()
    def mu_rollout(self) -> dict[str, torch.Tensor]:
        """Rollouts from ``D`` states resampled by ``E_gamma`` odds, one per episode start drawn; pairs picked with
        a uniform rollout and a truncated geometric(``eta``) step index."""
        g, idle = self.generator, self.idle["gamma"]
        pool = idle.data_pool(self.config.resample_pool, g)
        s0 = self.episode_starts[
            torch.randint(len(self.episode_starts), (self.config.resampled_rollouts,), generator=g, device=self.device)
        ]
        resampled, _ = idle.resampled(s0, pool, self.policy_sample, g, discount=self.config.learner.gamma)
        rows = self.learner.simulate(resampled, self.config.learner.rollout_horizon)
        weights = self.config.eta ** rows["t"]
        chosen = torch.multinomial(weights / weights.sum(), self.config.cost_samples, replacement=True, generator=g)
        return {"obs": rows["obs"][chosen], "action": rows["action"][chosen]}

    def fill_cost_buffer(self, idle_pairs: dict, rollout_pairs: dict) -> None:
        """Add ``cost_samples`` policy-like pairs mixed by ``f_A, f_B, f_D``; the oldest leave once full."""
        shares = torch.tensor([getattr(self.config, f) for f in SOURCES], dtype=torch.float64)
        counts = torch.round(shares / shares.sum() * self.config.cost_samples).long().tolist()
        for count, source in zip(counts, (idle_pairs, rollout_pairs, self.exploratory)):
            if count:
                self.cost_buffer.add(sample_rows(source, count, self.generator))

    def cost_step(self) -> float:
        """``cost_updates_per_iteration`` updates of the adversarial cost loss, then the reward's centring (with
        ``centre_reward``); the last loss."""
        loss = torch.tensor(float("nan"))
        for _ in range(self.config.cost_updates_per_iteration):
            expert = sample_rows(self.expert, self.config.cost_batch_size, self.generator)
            policy = self.cost_buffer.sample(self.config.cost_batch_size, self.generator)
            loss = self.learned_cost.update(adversarial_cost_loss, expert, policy)
        self.learned_cost.centre(self.data)
        return loss.item()

    def learner_step(self, updates: int) -> dict[str, float]:
        """``updates`` COMBO updates on the cost's reward; the last update's metrics."""
        for _ in range(updates):
            metrics = self.learner.update(self.learner_reward())
        return {k: v.item() for k, v in metrics.items()}

    def state_dict(self) -> dict:
        """What resumes the run: the learner, the cost piece, both Idle learners, the cost buffer, the iteration."""
        return {
            "learner": self.learner.state_dict(),
            "cost": self.learned_cost.state_dict(),
            "idle": {name: idle.state_dict() for name, idle in self.idle.items()},
            "cost_buffer": self.cost_buffer.state_dict(),
            "iteration": self.iteration,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.learner.load_state_dict(state["learner"])
        self.learned_cost.load_state_dict(state["cost"])
        for name, idle in self.idle.items():
            idle.load_state_dict(state["idle"][name])
        self.cost_buffer.load_state_dict(state["cost_buffer"])
        self.iteration = state["iteration"]

    def run_extras(self) -> dict:
        """The learner's extras plus the iteration count."""
        return {**super().run_extras(), "iterations": self.iteration}
