"""Soft actor-critic: the one SAC update that the online behaviour-policy trainer
and the offline COMBO learner share.

The twin critics are one :class:`EnsembleMLP` with two members; every optimiser
is fused Adam; metrics stay on the device as tensors until the caller asks.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from offirl_bench.nn import (
    EnsembleMLP,
    SquashedGaussianActor,
    autocast,
    compile_modules,
    descend,
    fused_adam,
    init_parameters,
    polyak_update,
)

CriticRegulariser = Callable[["SAC", dict[str, torch.Tensor], torch.Tensor], tuple[torch.Tensor, dict]]


@dataclass
class SACConfig:
    """Hyper-parameters of one SAC learner."""

    hidden: int = 256
    """Units in each hidden layer of the actor and the critics."""
    layers: int = 2
    """Hidden layers of the actor and the critics."""
    actor_lr: float = 3e-4
    """Learning rate of the actor."""
    critic_lr: float = 3e-4
    """Learning rate of the critics."""
    alpha_lr: float = 3e-4
    """Learning rate of the entropy temperature."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak factor of the target critics."""
    init_alpha: float = 1.0
    """Initial entropy temperature."""
    critic_layer_norm: bool = False
    """Layer normalisation in the critics' hidden layers."""
    precision: Literal["float32", "bfloat16"] = "float32"
    """``bfloat16`` runs the actor's and critics' layers under bfloat16 autocast (weights, optimiser state and
    losses stay float32); faster on CPUs with AMX and on GPUs."""


class SAC(nn.Module):
    """Actor, twin critics, target critics and automatic temperature (target entropy ``-|A|``)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: SACConfig,
        action_low: torch.Tensor | None = None,
        action_high: torch.Tensor | None = None,
    ):
        super().__init__()
        self.config = config
        self.actor = SquashedGaussianActor(obs_dim, act_dim, config.hidden, config.layers, action_low, action_high)
        self.critic = EnsembleMLP(
            2, obs_dim + act_dim, 1, config.hidden, config.layers, layer_norm=config.critic_layer_norm
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(float(config.init_alpha)).log())
        self.target_entropy = -float(act_dim)
        self.actor_opt = fused_adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = fused_adam(self.critic.parameters(), config.critic_lr)
        self.alpha_opt = fused_adam([self.log_alpha], config.alpha_lr)

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator) -> SAC:
        """Draw the actor's and critics' weights from ``generator`` (the targets copy the critics). Returns self."""
        init_parameters(self.actor, generator)
        init_parameters(self.critic, generator)
        self.critic_target.load_state_dict(self.critic.state_dict())
        return self

    def compile_critics(self, device: torch.device) -> bool:
        """``torch.compile`` the critics and their targets (see :func:`~offirl_bench.nn.compile_modules`)."""
        return compile_modules([self.critic, self.critic_target], device, "the critics")

    def q_values(self, obs: torch.Tensor, action: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Both critics' values, shape ``(2, batch)``; obs and action may carry a leading member axis."""
        net = self.critic_target if target else self.critic
        return net(torch.cat([obs, action], dim=-1)).squeeze(-1).float()

    def update(
        self,
        batch: dict[str, torch.Tensor],
        critic_regulariser: CriticRegulariser | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """One gradient step on critics, actor and temperature from ``batch``.

        ``batch`` holds ``obs``, ``action``, ``reward``, ``next_obs`` and ``done``.
        ``critic_regulariser(sac, batch, q)`` may add a term to the critic loss
        (COMBO's conservative term); it returns the term and its metrics. The
        actor's samples come from ``generator`` (``None``: the global RNG).
        """
        with self.autocast():
            return self._update(batch, critic_regulariser, generator)

    def autocast(self):
        """The precision context of the networks' forward passes (a no-op at ``float32``)."""
        return autocast(self.log_alpha.device, self.config.precision)

    def _update(self, batch: dict, critic_regulariser: CriticRegulariser | None, generator) -> dict[str, torch.Tensor]:
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_action, next_logp = self.actor.sample(batch["next_obs"], generator)
            next_q = self.q_values(batch["next_obs"], next_action, target=True).min(0).values
            target = batch["reward"] + self.config.gamma * (1 - batch["done"]) * (next_q - alpha * next_logp)
        q = self.q_values(batch["obs"], batch["action"])
        critic_loss = (q - target).pow(2).mean(1).sum()
        metrics: dict[str, torch.Tensor] = {"critic_loss": critic_loss.detach(), "q_mean": q.detach().mean()}
        if critic_regulariser is not None:
            extra, extra_metrics = critic_regulariser(self, batch, q)
            critic_loss = critic_loss + extra
            metrics.update(extra_metrics)
        descend(self.critic_opt, critic_loss)

        action, logp = self.actor.sample(batch["obs"], generator)
        self.critic.requires_grad_(False)
        actor_q = self.q_values(batch["obs"], action).min(0).values
        self.critic.requires_grad_(True)
        actor_loss = (alpha * logp - actor_q).mean()
        descend(self.actor_opt, actor_loss)

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        descend(self.alpha_opt, alpha_loss)
        self._update_target()
        metrics.update(actor_loss=actor_loss.detach(), alpha=alpha, entropy=-logp.detach().mean())
        return metrics

    def _update_target(self) -> None:
        polyak_update(self.critic_target, self.critic, self.config.tau)

    def get_extra_state(self) -> dict:
        """The three optimisers' states: ``state_dict()`` holds them beside the weights, so that one
        ``load_state_dict`` resumes training."""
        return {
            "actor": self.actor_opt.state_dict(),
            "critic": self.critic_opt.state_dict(),
            "alpha": self.alpha_opt.state_dict(),
        }

    def set_extra_state(self, state: dict) -> None:
        """Restore what :meth:`get_extra_state` returned."""
        self.actor_opt.load_state_dict(state["actor"])
        self.critic_opt.load_state_dict(state["critic"])
        self.alpha_opt.load_state_dict(state["alpha"])
