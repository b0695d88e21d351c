"""Learned costs: the cost network, its training step, and the base of the agents that hand a reward made from it to
the COMBO learner.

The reward forms and the absorbing state follow ``docs/ALGORITHMS.md`` ("From cost to reward")."""

from __future__ import annotations

import math
from collections.abc import Callable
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
from offirl_bench.nn import autocast, descend, fused_adam, init_parameters, mlp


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
    """The COMBO learner plus a cost network whose cost becomes the learner's reward."""

    cost_hidden: int = 32
    """Units per hidden layer of the cost network."""
    cost_layers: int = 2
    """Hidden layers of the cost network."""
    cost_lr: float = 1e-4
    """Learning rate of the cost network."""
    cost_batch_size: int = 512
    """Expert and policy-like (or exploratory) transitions per cost update (each)."""
    absorbing_cost: float = 1.0
    """Cost per step of the absorbing state after a termination (DAC-style): with 0, the learner maximises plain
    ``-c`` and, since every cost is positive, learns to end episodes early (measured: CAMERON on hopper-mixed fell
    within 10 steps); 1 makes a termination cost as much as staying maximally non-expert forever."""
    reward_form: RewardForm = "minus_cost"
    """How the cost ``c = sigmoid(z)`` becomes the learner's reward: ``minus_cost`` (``-c``), ``gail`` (``-log c``,
    the paper's GAIL-form regulariser), or ``airl`` (the logit ``log(1 - c) - log c = -z``). The absorbing state's
    reward is the same form at ``c = absorbing_cost`` (capped at 0.999, so the logit stays finite).

    The default stays ``minus_cost``. Hopper-mixed at the standard budget, on the portable datasets
    (``leaderboard/results/``; ``leaderboard/diagnostics/critic-scale/`` for the runs cut off before they
    finished):

    - ``minus_cost``: ORIL 59.7 (seed 0), TGR 19.6 / 67.8 / 21.0 (seeds 0-2, at the constant actor rate of
      the time; ORIL's and TGR's standard have decayed it since), CAMERON 55.3 / 26.4 / 106.6.
    - ``gail``: ORIL seed 1 was at 26.9 at 90k (best 47.3), with Q flat at the layer-normalised critic's ceiling;
      TGR seed 0 was at about 0 at 20k, its cost saturated at 1, where ``-log c`` is 0 whether the policy lives
      or falls.
    - On the earlier datasets, ORIL seed 0 scored 102.0 with ``gail`` and 7.9 with ``-c``.

    No form wins on every seed, and the two measured failures of ``gail`` come from the critic and the
    classifier, not from the form (``docs/ALGORITHMS.md``)."""

    reward_scale: float = 1.0
    """A factor on the learner's reward (the absorbing state's included). The critic's conservative term lifts Q on
    data rows by about ``learner.beta`` per step whatever the reward's scale, and layer-normalised critics cannot
    exceed a bound set by their output weights, so the reward's scale decides whether the critic reads it; 1: the
    form's own scale (the paper)."""
    centre_reward: bool = False
    """Shift every reward the learner sees (the absorbing state's included) by minus the mean step reward over
    ``D``'s pairs, recomputed whenever the cost changes (once after ORIL's and TGR's cost is learned, after each
    of CAMERON's cost steps). A constant shift of every step's reward and of the absorbing state's adds the same
    ``shift / (1 - gamma)`` to every return however early the episode ends, and leaves the conservative term's
    gap as it is, so the learner's objective keeps its optimum; what moves is the level its critics must reach,
    which layer-normalised critics bound; False: the form's own level (the paper). It is part of CAMERON's
    HalfCheetah standard (an ablation without it ended at 17.0 against 69.6; :class:`~baselines.cameron.CameronConfig`).
    ORIL's logit on halfcheetah-mixed (seed 0, ``leaderboard/diagnostics/oril-halfcheetah/``) moved only with it:
    19.3 at 100k (last five 21.4) centred, -1.3 (last five 0.6) uncentred; neither is a default there. On Hopper
    it is not a default: ORIL with ``gail`` centred (hopper-mixed, seed 1, standard budget;
    ``leaderboard/diagnostics/centre-reward-hopper/``) held its mean Q in training lower than the uncentred run
    did (220 at 100k, against 516 at 90k) and ended at 88.9, but its curve swung (78.4 at 40k, 5.0 at 85k;
    last five 39.8), where seed 1's published ``-c`` record ended at 86.1 with a last five of 81.1."""
    cost_gradient_penalty: float = 0.0
    """Weight of a zero-centred gradient penalty on the cost's logit, ``mean ||grad_x z(x^)||^2`` at points ``x^``
    on the lines between the batch's expert and other pairs (Thanh-Tung et al. 2019; DAC uses WGAN-GP's form,
    centred at 1). It keeps the classifier smooth, so the cost does not jump to 0 or 1 a short way off the expert's
    pairs; 0: none (the paper, ORIL, TGR)."""

    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(("cost_hidden", "cost_layers", "cost_batch_size"), AT_LEAST_ONE),
        **dict.fromkeys(("cost_lr", "reward_scale"), POSITIVE),
        **dict.fromkeys(("absorbing_cost", "cost_gradient_penalty"), NON_NEGATIVE),
    }
    ADDED_DEFAULTS: ClassVar[dict] = {"centre_reward": False}
    """Fields added after runs were recorded, at the defaults that are the code before them."""


@dataclass
class CostFirstConfig(LearnedCostConfig):
    """A learned-cost agent that learns its cost once, before the learner starts (ORIL, TGR)."""

    cost_updates: int = 10_000
    """Cost-network updates before the learner starts."""

    BOUNDS: ClassVar[dict] = {"cost_updates": NON_NEGATIVE}


CENTRING_ROWS = 65_536
"""At most this many evenly spaced pairs of ``D`` give the mean that ``centre_reward`` subtracts."""


def centring_pairs(data: OfflineData, device: torch.device) -> dict[str, torch.Tensor]:
    """Every ``step``-th pair of ``D_E ++ D_b`` (at most :data:`CENTRING_ROWS`), taken from each part's own rows
    without joining them: a fixed set, so centring draws no random numbers and a resumed run centres as the
    uninterrupted one did."""
    parts = (data.expert, data.exploratory)
    step = max(1, math.ceil(sum(len(part) for part in parts) / CENTRING_ROWS))
    chosen, offset = [], 0
    for part in parts:
        rows = np.arange((-offset) % step, len(part), step)
        chosen.append({k: np.asarray(getattr(part, k))[rows] for k in ("obs", "action")})
        offset += len(part)
    return {
        k: torch.as_tensor(np.concatenate([c[k] for c in chosen]), dtype=torch.float32, device=device)
        for k in ("obs", "action")
    }


CostLoss = Callable[[CostNetwork, dict, dict], torch.Tensor]
"""A classifier loss: ``loss(net, expert_batch, other_batch)``."""


class LearnedCost:
    """The cost piece: the cost network, its optimiser, and the learner's reward made from its cost."""

    def __init__(self, dims: dict, config: LearnedCostConfig, generator: torch.Generator):
        net = CostNetwork(dims["obs_dim"], dims["act_dim"], config.cost_hidden, config.cost_layers)
        self.net = init_parameters(net.to(generator.device), generator)
        self.optimiser = fused_adam(self.net.parameters(), config.cost_lr)
        self.config, self.device, self.generator = config, generator.device, generator
        self.shift = 0.0
        self.centring: dict[str, torch.Tensor] | None = None

    def update(self, loss: CostLoss, expert: dict, other: dict) -> torch.Tensor:
        """One optimiser step on ``loss(net, expert, other)``, plus the gradient penalty when it has a weight
        (forward passes at the learner's precision); returns the classifier's loss alone."""
        with autocast(self.device, self.config.learner.precision):
            value = loss(self.net, expert, other)
            total = value
            if self.config.cost_gradient_penalty > 0:
                total = value + self.config.cost_gradient_penalty * self.gradient_penalty(expert, other)
        descend(self.optimiser, total)
        return value.detach()

    def gradient_penalty(self, expert: dict, other: dict) -> torch.Tensor:
        """``mean ||grad_x z(x^)||^2`` over ``x^ = e x_expert + (1 - e) x_other``, ``e ~ U(0, 1)`` per row."""
        n = min(len(expert["obs"]), len(other["obs"]))
        share = torch.rand(n, 1, generator=self.generator, device=self.device)
        points = [(share * expert[k][:n] + (1 - share) * other[k][:n]).requires_grad_() for k in ("obs", "action")]
        (grads_obs, grads_action) = torch.autograd.grad(self.net.logits(*points).sum(), points, create_graph=True)
        return (grads_obs.square().sum(-1) + grads_action.square().sum(-1)).mean()

    def train(
        self, loss: CostLoss, data: OfflineData, generator: torch.Generator, logger: Logger, updates: int, name: str
    ) -> None:
        """``updates`` steps of ``loss`` on uniform batches of ``D_E`` and of the exploratory data."""
        keys = ("obs", "action", "timestep")
        expert = to_tensors(data.expert, self.device, keys)
        exploratory = to_tensors(data.exploratory, self.device, keys)
        size = self.config.cost_batch_size
        bar = logger.progress(updates, f"{name} cost")
        for update in range(1, updates + 1):
            value = self.update(loss, sample_rows(expert, size, generator), sample_rows(exploratory, size, generator))
            if update % self.config.log_every == 0:
                logger.log(update, {"cost_loss": value.item()}, section="cost")
            bar.update(1)
        bar.close()

    def reward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The cost's reward (:meth:`step_reward`), computed when the batch is drawn, plus the absorbing state's
        discounted reward on terminations."""
        gamma = self.config.learner.gamma
        with torch.no_grad():
            absorbing = batch["done"] * gamma / (1 - gamma) * self.absorbing_step_reward()
            return self.step_reward(batch["obs"], batch["action"]) + absorbing

    def step_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The learner's reward for a visited pair: ``reward_scale`` times its ``reward_form`` of the cost, plus
        the centring shift."""
        form = reward_from_logits(self.net.logits(obs, action), self.config.reward_form)
        return self.config.reward_scale * form + self.shift

    def absorbing_step_reward(self) -> float:
        """The learner's reward per step of the absorbing state after a termination (scaled and shifted alike)."""
        form = absorbing_reward(self.config.absorbing_cost, self.config.reward_form)
        return self.config.reward_scale * form + self.shift

    def centre(self, data: OfflineData) -> None:
        """With ``centre_reward``, set the shift to minus the mean step reward over ``D``'s
        :func:`centring_pairs` (chosen on the first call and kept) at the cost as it is now; without it, nothing."""
        if not self.config.centre_reward:
            return
        if self.centring is None:
            self.centring = centring_pairs(data, self.device)
        self.shift = 0.0
        with torch.no_grad():
            self.shift = -self.step_reward(self.centring["obs"], self.centring["action"]).mean().item()

    def state_dict(self) -> dict:
        """The network's weights and the optimiser's state."""
        return {"net": self.net.state_dict(), "optimiser": self.optimiser.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.net.load_state_dict(state["net"])
        self.optimiser.load_state_dict(state["optimiser"])


class LearnedCostAgent(ModelBasedAgent):
    """Base of the agents whose reward comes from a cost learned from the data, never from rewards."""

    uses_true_reward = False

    def build(self, dims: dict, generator: torch.Generator) -> None:
        """The actor and the cost network of a saved agent."""
        super().build(dims, generator)
        self.learned_cost = LearnedCost(dims, self.config, generator)

    def modules(self) -> dict:
        """The actor and the cost network."""
        return {"actor": self.actor, "cost": self.learned_cost.net}

    def learner_reward(self) -> Callable[[dict], torch.Tensor]:
        """The learned cost's reward (:meth:`LearnedCost.reward`)."""
        return self.learned_cost.reward

    def rollout_estimates(self, rows: dict[str, torch.Tensor]) -> dict[str, float]:
        """The learner's estimates plus ``model_cost``: the learned cost's mean over the rollouts' living steps
        (the model-side twin of the curve's ``mean_cost`` on the simulator's visited pairs)."""
        with torch.no_grad():
            cost = self.learned_cost.net(rows["obs"].flatten(0, 1), rows["action"].flatten(0, 1))
        alive = rows["alive"].flatten()
        return {**super().rollout_estimates(rows), "model_cost": ((cost * alive).sum() / alive.sum()).item()}

    @torch.no_grad()
    def cost(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The learned cost of a batch of state-action pairs, in [0, 1]."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        action_t = torch.as_tensor(np.asarray(action, dtype=np.float32), device=self.device)
        return self.learned_cost.net(obs_t, action_t).cpu().numpy()

    def state_dict(self) -> dict:
        """What resumes the run: the learner and the cost piece."""
        return {"learner": self.learner.state_dict(), "cost": self.learned_cost.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.learner.load_state_dict(state["learner"])
        self.learned_cost.load_state_dict(state["cost"])


class CostFirstAgent(LearnedCostAgent):
    """Base of ORIL and TGR, which differ only in their classifier's loss (:meth:`cost_loss`)."""

    Config = CostFirstConfig

    def fit(self, data: OfflineData, *, logger: Logger) -> None:
        """``docs/ALGORITHMS.md``, "ORIL" and "TGR": the dynamics ensemble and the learner; the cost classifier,
        learned once from ``D_E`` against the exploratory data with :meth:`cost_loss` (and centred, with
        ``centre_reward``); then the learner on the cost's reward."""
        generator = self.start_learner(data, logger, with_reward=False)
        self.learned_cost = LearnedCost(self.dims, self.config, generator)
        if not self.resume(logger):
            name = type(self).__name__
            self.learned_cost.train(self.cost_loss(), data, generator, logger, self.config.cost_updates, name)
        self.learned_cost.centre(data)
        self.train_learner(self.learner_reward(), logger)

    def cost_loss(self) -> CostLoss:
        """The classifier's loss at this config."""
        raise NotImplementedError
