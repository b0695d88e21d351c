"""Idle (paper Section 5.1, Algorithm 1): learning a policy's discounted occupancy ``rho_pi^g(s+, a+ | s)`` offline.

The evaluation function ``E(s+, a+ | s) in (0, 1)`` is a classifier whose odds
``E / (1 - E)`` converge to ``rho(s+, a+ | s) / P_D(s+, a+)``; the generator
``G(s)`` is a diagonal Gaussian over ``(s+, a+)`` trained to fool it. Losses
follow ``docs/ALGORITHMS.md`` (section "Idle"), which corrects the paper's signs and restores the factor
``g`` in front of ``w_c`` (C-learning's fixed point). Networks work on
standardised states and actions; :meth:`Idle.generate` returns raw ones.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
from torch import nn
from torch.nn import functional as F

from baselines.common import row_indices
from offirl_bench.config import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, Bound
from offirl_bench.errors import UserError
from offirl_bench.nn import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    autocast,
    descend,
    fused_adam,
    init_parameters,
    mlp,
    polyak_update,
)

PolicySampler = Callable[[torch.Tensor], torch.Tensor]
GeneratorLoss = Literal["adversarial", "weighted_mle"]


@dataclass
class IdleConfig:
    """Hyper-parameters of one Idle learner (the paper's appendix values by default)."""

    BOUNDS: ClassVar[dict] = {
        "hidden": AT_LEAST_ONE,
        "layers": AT_LEAST_ONE,
        "lr": POSITIVE,
        "batch_size": AT_LEAST_ONE,
        "lam": NON_NEGATIVE,
        "clip_scale": POSITIVE,
        "target_tau": Bound(0, 1, low_open=True),
        "mixture": AT_LEAST_ONE,
        "compose_from": Bound(0, 1, high_open=True),
        "resample_pool": AT_LEAST_ONE,
        "input_clip": NON_NEGATIVE,
        "evaluator_weight_decay": NON_NEGATIVE,
        "negatives": AT_LEAST_ONE,
        "expert_fraction": Bound(-1, 1),
        "pairs_expert_fraction": Bound(-1, 1),
        "state_dims": NON_NEGATIVE,
    }

    hidden: int = 64
    """Units per hidden layer of E and G."""
    layers: int = 3
    """Hidden layers of E and G."""
    lr: float = 1e-4
    """Learning rate of E and G."""
    batch_size: int = 256
    """Rows of each of the batches one update draws."""
    lam: float = 0.03
    """Weight ``lambda`` of the adversarial constraint (the paper: 0.03). Its data half weighs E's own odds
    ``w_d``, so a larger weight feeds them back: on Hopper at 0.1 the odds ran away (mean 83 over random pairs,
    where the true ratio's is 1), and at 0 E's resampled pairs drifted off sooner (``leaderboard/idle-mmd``)."""
    generator_loss: GeneratorLoss = "adversarial"
    """``adversarial``: the paper's ``-log E(G(s) | s)``, which is mode-seeking; ``weighted_mle``:
    ``-mean[w_d log G(s^, a^ | s)]``, maximum likelihood on data pairs weighted by E's odds (mass-covering)."""
    clip_scale: float = 1.0
    """The odds ``w_c`` and ``w_d`` are clipped at ``clip_scale / (1 - g)`` (the paper: 1)."""
    target_tau: float = 1.0
    """Polyak factor of a target copy of E that computes the bootstrapped odds ``w_c`` (as C-learning does with
    its target network); 1: no copy, ``w_c`` comes from E itself (the paper)."""
    mixture: int = 1
    """Components of the generator: 1, a diagonal Gaussian (the paper); more, a mixture of diagonal Gaussians,
    which can put mass on several modes of the occupancy. The adversarial loss trains the components' means and
    scales but not their weights (a component's choice has no gradient); the weighted MLE trains all three."""
    condition: Literal["state", "state_action"] = "state"
    """What E is conditioned on. ``state``: ``E(s+, a+ | s)``, the paper's form, whose fixed point treats the data's
    action ``a_t`` as the policy's; ``state_action``: ``E(s+, a+ | s, a)`` as C-learning does, trained on the data's
    ``(s_t, a_t)`` and queried at ``a ~ pi(s)``, which is unbiased when ``D``'s actions are not the policy's."""
    compose_from: float = 0.0
    """0: E and G learn the occupancy of their own discount ``g`` (the paper). A discount ``g1 < g``: they learn
    ``g1``'s occupancy, and ``g``'s is sampled by composing it (:func:`compose`): G, or E's resampling, applied
    ``N ~ Geometric((1 - g) / (1 - g1))`` times, each from the last sample's state. A sum of ``N`` geometric
    horizons of ``g1`` is a geometric horizon of ``g`` (the composition of gamma-models, Janner et al. 2020), so
    the bootstrapped fixed point is ``g1``'s, whose positive term weighs ``1 - g1`` instead of ``1 - g``. A ``g1``
    at or above ``g`` changes nothing."""
    terminal: Literal["dropped", "absorbing"] = "dropped"
    """What a terminal transition of ``D`` leaves of the occupancy. ``dropped`` (the paper): the bootstrapped term
    stops there, so the discounted mass after it is lost, and futures through terminal states are under-weighted
    once normalised. ``absorbing``: the episode stays at its last pair, which takes the whole remaining mass
    ``(1 - g) + g``, as an absorbing terminal state does (and as composed samples, which stop at a terminal state,
    and the idle-mmd experiment's real futures have it)."""
    future: Literal["state_action", "state"] = "state_action"
    """What E and G model of the future. ``state_action``: the pair ``(s+, a+)`` (the paper), so E's odds hold the
    action part ``pi(a+ | s+) / beta(a+ | s+)`` of the ratio, and a resampled pair keeps the data's action.
    ``state``: the state ``s+`` alone, with ``a+ ~ pi(s+)`` drawn from the policy, since the occupancy factors as
    ``rho(s+) pi(a+ | s+)``; E then needs no action ratio, and every sample takes its action from the policy.
    Measured (``leaderboard/idle-mmd/README.md``): on ant-mixed it brings E's resampled pairs closer on the
    positions and velocities (0.47-0.64x the data marginal against 0.63-1.06x), but on hopper-mixed it meets no
    target where pairs meet three of six cases: the data's actions help E find the policy-like trajectories."""
    sample_by: Literal["generator", "resampling"] = "generator"
    """How :meth:`Idle.generate` draws ``(s+, a+)`` from a state. ``generator``: from G (the paper). ``resampling``:
    one pair of a fresh pool of ``resample_pool`` pairs of ``D``, drawn with probability ``∝ E / (1 - E)``
    (self-normalised importance resampling, which the paper's appendix calls equivalent to sampling G). It asks
    nothing of G's family, so it can follow an occupancy that a diagonal Gaussian cannot; G is still trained,
    since E's adversarial term takes G's samples. It can only return pairs of ``D``, and none is a terminal state
    (an episode's terminal state is only its last transition's next state), so a composed chain never stops at
    one: for Hopper's weakest Idle policy at g 0.99, a quarter of whose real futures are terminal states, a
    perfect E composed from g 0.9 comes no closer than 0.50-0.51x the data marginal's MMD² at seeds 0-2 (0.34x
    from g 0.95; ``scripts/idle_probes.py floor``, session 44); ``terminal_pairs`` adds ``D``'s terminal states."""
    terminal_pairs: bool = False
    """Whether the future pairs E is trained against (and G's ``s_hat``) and every resampling pool also hold ``D``'s
    terminal states, the next states of its terminal transitions (as many as there are), each with the policy's
    action there, as the real futures have it. ``False`` (the paper): the pairs are ``D``'s rows, none of which is a
    terminal state, so a resampling never returns one and a composed chain never stops. E's odds are then relative
    to the marginal over both, which the pools share. It needs ``terminal=absorbing``, so that a terminal pair
    holds the mass after it, and the environment's termination rule, which tells the pairs at terminal states
    apart. Measured on hopper-mixed with the two shares (``leaderboard/idle-mmd/README.md``, session 45, seeds
    0-2): a perfect E's floor for step-0050000 at g 0.99 falls only from 0.50x to 0.43x the data marginal, since
    ``D``'s terminal states are the random and medium policies' falls; the runs bring that case closer (G/marginal
    0.80 against 0.88 with ``terminal=absorbing`` alone) without meeting it, and meet 1 of 6 cases against 3, so
    it is off by default."""
    resample_pool: int = 4096
    """Pairs of ``D`` in the pool of each ``resampling`` draw."""
    input_clip: float = 0.0
    """Standardised inputs of E and G are clamped to ``[-input_clip, input_clip]``; 0: not clamped (the paper).
    On ant-mixed, 72 of the 105 state dimensions (contact forces) are zero on over 90% of the rows, so their rare
    non-zero values stand 10-60 standard deviations out. A clamp at 3 delays E's drift there but does not stop it
    (``leaderboard/idle-mmd/README.md``, the ``dims`` probe), so it is off by default."""
    evaluator_weight_decay: float = 0.0
    """L2 weight decay of E's optimiser (Adam's ``weight_decay``); 0: none (the paper). It pulls E's logits toward
    0 (odds 1) where the data do not hold them up, so rare inputs (Ant's contact forces) move its odds less.
    Measured on ant-mixed (``leaderboard/idle-mmd/README.md``, the ``dims`` probe, session 17): 1e-3 and 1e-2
    stop E's drift (its resampled pairs stay within 0.76-1.51x the data marginal, where 0 reaches 4.7x) only by
    keeping its odds near constant, and 1e-4 drifts as 0 does; so it stays 0."""
    evaluator_loss: Literal["c_learning", "td_infonce"] = "c_learning"
    """How E learns. ``c_learning`` (the paper's): a classifier trained by C-learning's bootstrapped cross-entropy,
    whose odds ``E / (1 - E)`` are the ratio ``rho / P_D``. ``td_infonce``: temporal-difference InfoNCE (Zheng,
    Salakhutdinov and Eysenbach, *Contrastive Difference Predictive Coding*, ICLR 2024), a cross-entropy over
    ``negatives`` pairs of ``D`` per row: the one-step term's positive is the next pair, and the bootstrapped term's
    targets are the softmax of E's target copy at the next state over the same pairs, so no odds enter the loss
    unbounded (C-learning's ``w_c`` is clipped at ``clip_scale / (1 - g)``). Its ``exp(logit)`` is the ratio up
    to a factor per conditioning state, which resampling's softmax cancels and G's odds ``w_d`` divide out over
    the negatives. The adversarial term (``lam``) is a classifier's, so it must be 0; with
    ``sample_by=resampling`` G is not trained, since nothing reads it. Measured (``leaderboard/idle-mmd/README.md``,
    the ``dims`` probe, session 18): on ant-mixed it does not run away where C-learning does (0.64-1.61x the data
    marginal against up to 4.7x), but it stays close to flat there; on hopper-mixed it is level with C-learning
    at 3000 updates (0.66 against 0.64x) and then stops improving (the full experiment at batch 256: no case meets
    the targets, against three of six for C-learning at 1024), and with a fast target copy it drifts too. So it is
    not the default."""
    negatives: int = 64
    """Pairs of ``D`` in each row's softmax under ``evaluator_loss=td_infonce`` (the first of the batch's future
    pairs); one update evaluates E on ``3 x batch_size x negatives`` (condition, pair) rows."""
    expert_fraction: float = -1.0
    """Share of every draw from ``D`` (the four of an update's batch, and a resampling pool; only the conditions'
    under ``expert_draws=conditions``, where the pairs take ``pairs_expert_fraction``'s) taken from the expert's
    rows ``D_E``, the rest from ``D_b``, as the learner's ``expert_fraction``; negative: uniform over ``D`` (the
    paper). In every draw, E's odds are then relative to this reweighted marginal, which the pool's draw shares,
    so the resampling still targets the occupancy; what changes is where E is trained: on the mixed tasks the 10
    expert episodes are about 0.5% of ``D``, so E rarely sees the conditions of an expert-level policy's futures.
    Measured at 0.25 (``leaderboard/idle-mmd/README.md``, session 40): HalfCheetah's expert-level policy is met at
    g 0.99 for the first time (E's resampled pairs at 0.21x the data marginal, against 0.80x), but the two weaker
    policies' pairs run away after 2000-4500 updates (to 1.5-2.2x), so 1 of 6 cases is met against 4; Hopper
    meets 3 of 6 either way. At 0.05 HalfCheetah meets 4 of 6, as without it: the weaker policies hold, and the
    expert-level one comes closer (0.53 and 0.61x against 0.76 and 0.80x) but is not met. So it stays off."""
    expert_draws: Literal["all", "conditions"] = "all"
    """Which draws from ``D`` take ``expert_fraction``'s share: ``all`` (the four of an update's batch and every
    resampling pool); ``conditions``: only the two whose states condition E and G (the transitions ``s_t`` and the
    states ``s``), while the future pairs, the pairs ``s_hat`` and every pool stay uniform over ``D``. Then E is
    trained more often where the expert-level policies' futures start, and its odds stay relative to ``D``'s own
    marginal (the classifier's optimum given a condition does not depend on how the conditions are drawn), so no
    pool holds a share of expert pairs for E to overfit. Measured at ``expert_fraction=0.25``
    (``leaderboard/idle-mmd/README.md``, session 41): Hopper meets all targets in 4 of 6 cases (3 without the
    share), HalfCheetah in 3 of 6 (4 without); the weaker HalfCheetah policies' resampled pairs no longer run
    away, and the expert-level one is not met (E-resampled 0.44x the data marginal at g 0.99, where the share in
    every draw gave 0.21x). By the rule written before the runs it is no gain, so it stays ``all``. Averaged over
    seeds 0-2 (session 43): 7 of the 12 HalfCheetah and Hopper cases met, against 5 without a share; over seeds
    0-4 (session 44): 6."""
    pairs_expert_fraction: float = -1.0
    """Under ``expert_draws=conditions``, the share of the future pairs, the pairs ``s_hat`` and every pool taken
    from ``D_E`` (E's odds are then relative to that reweighted marginal, which the pools share); negative: uniform
    over ``D``. So the conditions and the pairs can take two shares, a large one where E must learn the
    expert-level policies' futures and a small one among the negatives.
    Measured at ``expert_fraction=0.25`` and 0.05 here (``leaderboard/idle-mmd/README.md``, session 42):
    HalfCheetah meets all targets in 5 of 6 cases, its best (the expert-level policy at g 0.99 for the first
    time without the weaker ones running away: E-resampled 0.28x the data marginal), but Hopper in 3 of 6
    against 4 with the pairs uniform. By the rule written before the runs it is no gain for the experiment as a
    whole, so it stays off. At seed 1 the same setting meets 2 of 6 on each, so a count from one seed does not
    tell settings apart that differ by one or two cases. Averaged over seeds 0-2 (session 43): 7 of the 12
    HalfCheetah and Hopper cases, as many as ``expert_draws=conditions`` with the pairs uniform (no share: 5), and
    the only setting that meets HalfCheetah's expert-level policy at g 0.99 at every seed; by the rule written
    before the runs the two are not told apart. Over seeds 0-4 (session 44) both meet 6 of the 12, and this
    one's mean largest ratio is 0.032 lower (0.522 against 0.554), past the rule's 0.03: the idle-mmd
    experiment's best setting. It stays off here, as CAMERON's Idle is the paper's until a setting meets the
    targets."""
    state_dims: int = 0
    """E and G read only the first ``state_dims`` dimensions of every state (0: all of them, the paper). Ant-v5's
    first 27 are its positions and velocities, the rest its contact forces, so ``state_dims=27`` gives E the
    observation of Ant-v5 with ``include_cfrc_ext_in_observation=False`` (as D4RL's Ant under MuJoCo 2.0, whose
    contact forces were zeros), while the policy still acts on the whole one. G then models only those dimensions
    and cannot give a whole state, so it needs ``sample_by=resampling``, whose pairs are whole rows of ``D``.
    Measured on ant-mixed at 27 with the two shares (``leaderboard/idle-mmd/README.md``, session 45, seeds 0-2):
    E's drift is gone (no case past 1.2x the data marginal, against 2-5x on all 113 features), but no case is
    met: the two weaker policies' resampled pairs stay at 0.8-1.0x the marginal, above the one-step successor's
    0.33-0.90x. So it is off by default, and Ant's observation stays whole."""
    evaluator_distances: bool = False
    """E also reads, for each state dimension it reads, the squared difference of the future state and the
    conditioning state, both standardised (the paper's E reads the two side by side only). The log-odds of an
    occupancy that stays near its start state fall with such distances, which a ReLU network can only piece
    together from the two states; given them, it need not. Measured on ant-mixed's positions and velocities (the
    two shares, ``scripts/idle_probes.py odds step-0170000``, g 0.9; ``leaderboard/idle-mmd/README.md``, session
    46): E's resampled MMD² over updates 6000-12000 is 1.41x that without it (0.0250 against 0.0178), so it is
    off by default."""
    precision: Literal["float32", "bfloat16"] = "float32"
    """``bfloat16`` runs E's and G's layers under bfloat16 autocast (float32 weights, optimiser state, losses)."""

    def __post_init__(self):
        if self.evaluator_loss == "td_infonce" and self.lam > 0:
            raise UserError(
                "lam must be 0 with evaluator_loss=td_infonce (it weighs the adversarial term of C-learning's "
                "classifier): set lam=0 too"
            )
        if self.expert_draws == "conditions" and self.expert_fraction < 0:
            raise UserError(
                "expert_draws=conditions places expert_fraction's share, which is off: set expert_fraction too"
            )
        if self.expert_draws == "all" and self.pairs_expert_fraction >= 0:
            raise UserError(
                "pairs_expert_fraction is the pairs' share under expert_draws=conditions (under all they take "
                "expert_fraction's): set expert_draws=conditions too"
            )
        if self.terminal_pairs and self.terminal != "absorbing":
            raise UserError(
                "terminal_pairs puts terminal states among the pairs, which hold the mass after them only under "
                "terminal=absorbing: set terminal=absorbing too"
            )
        if self.state_dims > 0 and self.sample_by != "resampling":
            raise UserError(
                "state_dims leaves G without the other state dimensions, so it cannot sample whole states: set "
                "sample_by=resampling too"
            )


PairSampler = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
RESAMPLING_ROWS = 1 << 20
"""Most (state, pool pair) rows one evaluator call of :meth:`Idle.resample` takes; more states go in chunks."""
HIDDEN_PASS_PAIRS = 1 << 12
"""Most (state, pair) rows that meet E's hidden layers at a time in a resampling (:attr:`Idle.hidden_pass_pairs`;
at least one state's whole pool): one state of a pool of 4096 keeps each hidden layer's output (1 MiB) in cache.
``offirl-bench bench --only "idle resampling"`` times it against ``RESAMPLING_ROWS`` (the one pass per 256 states
of a pool of 4096 before session 47); the draws are the same (``tests/test_idle.py``)."""


def check_state_dims(state_dims: int, obs_dim: int) -> None:
    """Refuse a ``state_dims`` beyond the states' ``obs_dim`` dimensions."""
    if state_dims > obs_dim:
        raise UserError(f"state_dims={state_dims} is more than the {obs_dim} dimensions of the states")


def learned_discount(config: IdleConfig, discount: float) -> float:
    """The discount E and G learn for the occupancy of ``discount``: ``compose_from`` when it is below it."""
    return config.compose_from if 0 < config.compose_from < discount else discount


@torch.no_grad()
def compose(
    sample: PairSampler,
    s: torch.Tensor,
    continue_probability: float,
    generator: torch.Generator | None = None,
    terminated: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(s+, a+)`` after ``N`` applications of ``sample`` (raw states to raw pairs), each from the last sample's
    state, where after every application a row goes on with ``continue_probability``: ``N ~ Geometric(1 -
    continue_probability)``. At 0, one application and no random draw. A row whose sample is a terminal state
    (``terminated``) stays there, as an episode ends at its terminal state."""
    s_plus, a_plus = sample(s)
    if continue_probability <= 0:
        return s_plus, a_plus
    going_on = torch.rand(len(s), generator=generator, device=s.device) < continue_probability
    while True:
        if terminated is not None:
            going_on &= ~terminated(s_plus)
        if not going_on.any():
            return s_plus, a_plus
        rows = going_on.nonzero().squeeze(1)
        s_plus[rows], a_plus[rows] = sample(s_plus[rows])
        going_on[rows] = torch.rand(len(rows), generator=generator, device=s.device) < continue_probability


class Idle(nn.Module):
    """The evaluation function E and the generator G of the occupancy of one discount ``g``."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        discount: float,
        config: IdleConfig,
        obs_mean: torch.Tensor,
        obs_std: torch.Tensor,
        act_mean: torch.Tensor,
        act_std: torch.Tensor,
        terminated: Callable[[torch.Tensor], torch.Tensor] | None = None,
        data: tuple[torch.Tensor, torch.Tensor] | None = None,
        expert_rows: int = 0,
    ):
        """``terminated``, the environment's termination rule on raw states, ends composed samples; ``data``, the
        raw states and actions of ``D`` (and its terminal states under ``terminal_pairs``), is where future pairs and
        ``sample_by=resampling``'s pools are drawn; its first
        ``expert_rows`` rows are ``D_E``'s (for ``expert_fraction``)."""
        super().__init__()
        check_state_dims(config.state_dims, obs_dim)
        self.config, self.obs_dim, self.act_dim = config, obs_dim, act_dim
        self.read_dim = config.state_dims or obs_dim
        """The state dimensions E and G read (``state_dims``)."""
        condition_dim = self.read_dim + (act_dim if config.condition == "state_action" else 0)
        self.future_dim = self.read_dim + (act_dim if config.future == "state_action" else 0)
        distances = self.read_dim if config.evaluator_distances else 0
        self.evaluator = mlp(condition_dim + self.future_dim + distances, 1, config.hidden, config.layers)
        self.evaluator_target = copy.deepcopy(self.evaluator).requires_grad_(False) if config.target_tau < 1 else None
        outputs = config.mixture * 2 * self.future_dim + (config.mixture if config.mixture > 1 else 0)
        self.generator_net = mlp(self.read_dim, outputs, config.hidden, config.layers)
        self.register_buffer("obs_mean", obs_mean[: self.read_dim].float())
        self.register_buffer("obs_std", obs_std[: self.read_dim].float().clamp_min(1e-6))
        self.register_buffer("act_mean", act_mean.float())
        self.register_buffer("act_std", act_std.float().clamp_min(1e-6))
        self.e_opt = fused_adam(self.evaluator.parameters(), config.lr, config.evaluator_weight_decay)
        self.g_opt = fused_adam(self.generator_net.parameters(), config.lr)
        self.discount = learned_discount(config, discount)
        """The discount E and G learn (``compose_from`` when it is below the occupancy's)."""
        self.continue_probability = self.continuation(discount)
        """:func:`compose`'s: 0 when E and G learn the occupancy's own discount."""
        self.max_weight = config.clip_scale / (1.0 - self.discount)
        self.terminated = terminated
        if config.sample_by == "resampling" and data is None:
            raise ValueError("an Idle that samples by resampling needs the data's states and actions")
        if config.terminal_pairs and terminated is None:
            raise ValueError("an Idle with terminal_pairs needs the environment's termination rule")
        self.data, self.expert_rows = data, expert_rows
        self.hidden_pass_pairs = HIDDEN_PASS_PAIRS
        """Most (state, pair) rows that meet E's hidden layers at a time in :meth:`resampling_probabilities`."""

    def continuation(self, discount: float) -> float:
        """:func:`compose`'s continue probability for the occupancy of ``discount``, at or above the learnt one."""
        if discount < self.discount:
            raise ValueError(f"an Idle that learnt g = {self.discount} cannot sample the occupancy of g = {discount}")
        return (discount - self.discount) / (1.0 - self.discount)

    def _pair(self, s_plus: torch.Tensor, a_plus: torch.Tensor) -> torch.Tensor:
        return torch.cat([self._state(s_plus), (a_plus - self.act_mean) / self.act_std], -1)

    def _state(self, s: torch.Tensor) -> torch.Tensor:
        return (s[..., : self.read_dim] - self.obs_mean) / self.obs_std

    def _future(self, s_plus: torch.Tensor, a_plus: torch.Tensor) -> torch.Tensor:
        """What E and G see of a raw future pair, standardised: the pair, or with ``future=state`` its state."""
        return self._pair(s_plus, a_plus) if self.config.future == "state_action" else self._state(s_plus)

    def _raw_future(self, sample: torch.Tensor, policy: PolicySampler | None) -> tuple[torch.Tensor, torch.Tensor]:
        """A standardised sample of G as a raw ``(s+, a+)``; with ``future=state``, ``a+`` is the policy's."""
        if self.config.future == "state_action":
            s_plus, a_plus = sample.split([self.obs_dim, self.act_dim], -1)
            return s_plus * self.obs_std + self.obs_mean, a_plus * self.act_std + self.act_mean
        s_plus = sample * self.obs_std + self.obs_mean
        return s_plus, self._policy_actions(policy, s_plus)

    def _policy_actions(self, policy: PolicySampler | None, s: torch.Tensor) -> torch.Tensor:
        if policy is None:
            raise ValueError("an Idle of future=state or terminal_pairs needs the policy for the future actions")
        return policy(s)

    def _condition(self, s: torch.Tensor, a: torch.Tensor | None) -> torch.Tensor:
        if self.config.condition == "state":
            return self._state(s)
        if a is None:
            raise ValueError("an Idle conditioned on (s, a) needs the action at s")
        return self._pair(s, a)

    def logits(
        self, s: torch.Tensor, pair: torch.Tensor, a: torch.Tensor | None = None, target: bool = False
    ) -> torch.Tensor:
        """``log(E / (1 - E))`` for a standardised pair given a raw state (and raw action), shape ``(batch,)``;
        ``target``: from E's target copy, when there is one."""
        condition, pair = self._clipped(self._condition(s, a)), self._clipped(pair)
        inputs = [condition, pair]
        if self.config.evaluator_distances:
            inputs.append((pair[:, : self.read_dim] - condition[:, : self.read_dim]).pow(2))
        return self._evaluator(target)(torch.cat(inputs, -1)).squeeze(-1).float()

    def _evaluator(self, target: bool) -> nn.Module:
        """E, or with ``target`` its target copy when there is one."""
        return self.evaluator_target if target and self.evaluator_target is not None else self.evaluator

    def _clipped(self, inputs: torch.Tensor) -> torch.Tensor:
        clip = self.config.input_clip
        return inputs.clamp(-clip, clip) if clip > 0 else inputs

    def log_ratio(
        self, s: torch.Tensor, s_plus: torch.Tensor, a_plus: torch.Tensor, a: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``log(E / (1 - E))(s+, a+ | s)``: the estimate of ``log rho(s+, a+ | s) - log P_D(s+, a+)`` (with
        ``future=state``, of ``log rho(s+ | s) - log P_D(s+)``, and ``a_plus`` is ignored).

        ``a`` is the policy's action at ``s``; only an Idle conditioned on ``state_action`` needs it."""
        return self.logits(s, self._future(s_plus, a_plus), a)

    def _mixture(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Component log-weights ``(batch, K)``, means and log standard deviations ``(batch, K, pair)``."""
        k, pair_dim = self.config.mixture, self.future_dim
        out = self.generator_net(self._clipped(self._state(s))).float()
        log_weights = out.new_zeros(len(s), 1) if k == 1 else out[:, -k:].log_softmax(-1)
        mean, log_std = out[:, : k * 2 * pair_dim].view(len(s), k, 2 * pair_dim).chunk(2, -1)
        return log_weights, mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _sample_pair(self, s: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        log_weights, mean, log_std = self._mixture(s)
        if self.config.mixture > 1:
            pick = torch.multinomial(log_weights.exp(), 1, generator=generator).squeeze(-1)
            rows = torch.arange(len(s), device=s.device)
            mean, log_std = mean[rows, pick], log_std[rows, pick]
        else:
            mean, log_std = mean[:, 0], log_std[:, 0]
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        return mean + log_std.exp() * noise

    def _generator_loss(
        self, s, a, hat: torch.Tensor, w_d: torch.Tensor, generator, log_normaliser: torch.Tensor | float = 0.0
    ) -> torch.Tensor:
        """Weighted MLE of G on the data pairs ``hat`` (odds ``w_d``), or the adversarial ``-log E(G(s))``, E's logit
        less ``log_normaliser`` (its per-state offset under ``td_infonce``; 0 for C-learning's classifier)."""
        if self.config.generator_loss == "weighted_mle":
            log_weights, mean, log_std = self._mixture(s)
            # per component (batch, K): the diagonal Gaussian's log density of hat, up to a constant
            component = (-0.5 * ((hat[:, None] - mean) / log_std.exp()) ** 2 - log_std).sum(-1)
            log_density = torch.logsumexp(log_weights + component, -1)
            return -(w_d * log_density).mean()
        self.evaluator.requires_grad_(False)
        loss = F.softplus(log_normaliser - self.logits(s, self._sample_pair(s, generator), a)).mean()
        self.evaluator.requires_grad_(True)
        return loss

    @torch.no_grad()
    def generate(
        self,
        s: torch.Tensor,
        generator: torch.Generator | None = None,
        discount: float | None = None,
        policy: PolicySampler | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples ``(s+, a+)`` of the occupancy of ``discount`` (by default Idle's own) in raw units: ``G(s)``, or
        with ``sample_by=resampling`` :meth:`resampled` from a fresh pool of ``D``, composed when ``compose_from``
        is set. ``policy`` gives the policy's actions at the states, which resampling by an Idle conditioned on
        ``state_action`` needs, and an Idle of ``future=state`` for every sample's action."""
        if self.config.sample_by == "resampling":
            pool = self.data_pool(self.config.resample_pool, generator)
            return self.resampled(s, pool, policy, generator, discount)

        def once(states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return self._raw_future(self._sample_pair(states, generator), policy)

        return compose(once, s, self._continuation(discount), generator, self.terminated)

    def data_pool(self, size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``size`` raw ``concat(s, a)`` rows of ``D`` drawn by :meth:`pair_rows` (uniformly unless
        :attr:`pairs_share` is set), a pool for :meth:`resampled`."""
        obs, action = self.data
        rows = self.pair_rows(size, len(obs), generator)
        return torch.cat([obs[rows], action[rows]], -1)

    def rows(self, n: int, size: int, generator: torch.Generator | None) -> torch.Tensor:
        """``n`` row indices of ``D`` (``size`` rows) for the states that condition E and G, with
        ``expert_fraction`` of them from ``D_E`` when set."""
        device = self.obs_mean.device
        return row_indices(n, size, generator, self.expert_rows, self.config.expert_fraction, device)

    def pair_rows(self, n: int, size: int, generator: torch.Generator | None) -> torch.Tensor:
        """``n`` row indices of ``D`` for future pairs and pools, with :attr:`pairs_share` of them from ``D_E``."""
        return row_indices(n, size, generator, self.expert_rows, self.pairs_share, self.obs_mean.device)

    @property
    def pairs_share(self) -> float:
        """The share of future pairs and pools drawn from ``D_E`` (negative: uniform over ``D``):
        ``expert_fraction`` under ``expert_draws=all``, else ``pairs_expert_fraction``."""
        config = self.config
        return config.expert_fraction if config.expert_draws == "all" else config.pairs_expert_fraction

    @property
    def pools_are_uniform(self) -> bool:
        """Whether :meth:`data_pool` draws uniformly over ``D``'s rows and nothing else: no :attr:`pairs_share`
        and no terminal states among the pairs, so a uniform pool of ``D`` is the marginal E's odds are over."""
        return self.pairs_share < 0 and not self.config.terminal_pairs

    def batch(self, tensors: dict[str, torch.Tensor], generator: torch.Generator) -> dict:
        """One update's batch of ``batch_size`` rows from ``D`` (:func:`idle_batch`): conditions drawn by
        :meth:`rows`, pairs by :meth:`pair_rows`."""
        pairs = self.data if self.config.terminal_pairs else None
        return idle_batch(tensors, self.config.batch_size, generator, self.rows, self.pair_rows, pairs)

    @torch.no_grad()
    def resampled(
        self,
        s: torch.Tensor,
        pool: torch.Tensor,
        policy: PolicySampler | None = None,
        generator: torch.Generator | None = None,
        discount: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples ``(s+, a+)`` of the occupancy of ``discount`` (by default Idle's own): :meth:`resample` from
        ``pool`` (raw ``concat(s, a)`` rows, those at terminal states given the policy's actions under
        ``terminal_pairs``), composed when ``compose_from`` is set."""
        if self.config.terminal_pairs:
            pool = torch.cat(self.with_terminal_actions(*pool.split([self.obs_dim, self.act_dim], -1), policy), -1)

        def once(states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            actions = policy(states) if self.config.condition == "state_action" else None
            s_plus, a_plus = self.resample(states, actions, pool, generator)
            if self.config.future == "state":
                a_plus = self._policy_actions(policy, s_plus)
            return s_plus, a_plus

        return compose(once, s, self._continuation(discount), generator, self.terminated)

    @torch.no_grad()
    def resample(
        self, s: torch.Tensor, a: torch.Tensor | None, pool: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """For each raw state (and the policy's action there), one ``(s+, a+)`` of ``pool`` drawn with probability
        ``∝ E / (1 - E)``: self-normalised importance resampling by E's odds."""
        chunk, choices = max(1, RESAMPLING_ROWS // len(pool)), []
        for start in range(0, len(s), chunk):
            actions = None if a is None else a[start : start + chunk]
            probabilities = self.resampling_probabilities(s[start : start + chunk], actions, pool)
            choices.append(torch.multinomial(probabilities, 1, generator=generator).squeeze(1))
        choice = torch.cat(choices)
        s_plus, a_plus = pool.split([self.obs_dim, self.act_dim], -1)
        return s_plus[choice], a_plus[choice]

    @torch.no_grad()
    def resampling_probabilities(self, s: torch.Tensor, a: torch.Tensor | None, pool: torch.Tensor) -> torch.Tensor:
        """``(len(s), len(pool))``: for each raw state (and the policy's action there) the probability
        ``∝ E / (1 - E)`` of each raw ``concat(s, a)`` row of ``pool``, E's hidden layers taking at most
        :attr:`hidden_pass_pairs` (state, pair) rows at a time."""
        s_plus, a_plus = pool.split([self.obs_dim, self.act_dim], -1)
        logits = self._logits_over(s, a, self._future(s_plus, a_plus), pairs_per_pass=self.hidden_pass_pairs)
        return torch.softmax(logits, 1)

    def _logits_over(
        self,
        s: torch.Tensor,
        a: torch.Tensor | None,
        pairs: torch.Tensor,
        target: bool = False,
        pairs_per_pass: int = 0,
    ) -> torch.Tensor:
        """``(len(s), len(pairs))``: E's logit of every standardised pair given each raw state (and action). E's
        first layer is applied to the conditions and to the pairs apart and summed, so that the ``len(s) x
        len(pairs)`` rows meet only the hidden layers, at most ``pairs_per_pass`` of them at a time (0: all); under
        ``evaluator_distances`` the squared differences' weights ``W`` enter as ``sum_i W_i (p_i - c_i)^2 = W p^2
        + W c^2 - 2 sum_i W_i c_i p_i``."""
        net = self._evaluator(target)
        first, rest = net[0], net[1:]
        condition, pairs = self._clipped(self._condition(s, a)), self._clipped(pairs)
        distances = self.read_dim if self.config.evaluator_distances else 0
        weight_condition, weight_pair, weight_distance = first.weight.split(
            [condition.shape[1], pairs.shape[1], distances], 1
        )
        from_conditions, from_pairs = condition @ weight_condition.T + first.bias, pairs @ weight_pair.T
        if distances:
            c, p = condition[:, :distances], pairs[:, :distances]
            from_conditions = from_conditions + c.pow(2) @ weight_distance.T
            from_pairs = from_pairs + p.pow(2) @ weight_distance.T

        def first_layer(rows: slice) -> torch.Tensor:
            hidden = from_conditions[rows, None] + from_pairs[None]
            if distances:
                hidden = hidden - 2 * torch.einsum("pi,ski->spk", p, c[rows, None, :] * weight_distance[None])
            return hidden

        step = max(1, pairs_per_pass // len(pairs) if pairs_per_pass else len(s))
        starts = range(0, len(s), step) or [0]  # no states still give their (0, len(pairs)) logits
        return torch.cat([rest(first_layer(slice(i, i + step))) for i in starts]).squeeze(-1).float()

    @torch.no_grad()
    def with_terminal_actions(
        self, s: torch.Tensor, a: torch.Tensor, policy: PolicySampler | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw pairs ``(s, a)``, where under ``terminal_pairs`` each pair at a terminal state takes the policy's action
        (a terminal state of ``D`` has no action of its own)."""
        if not self.config.terminal_pairs:
            return s, a
        at_terminal = self.terminated(s)
        if at_terminal.any():
            a = a.clone()
            a[at_terminal] = self._policy_actions(policy, s[at_terminal])
        return s, a

    def _continuation(self, discount: float | None) -> float:
        return self.continue_probability if discount is None else self.continuation(discount)

    def update(
        self, batch: dict[str, torch.Tensor], policy: PolicySampler, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """One update of E then G (Algorithm 1, steps 1 to 5).

        ``batch`` holds transitions ``s_t, s_t1, done``, future pairs ``s_plus, a_plus``,
        states ``s`` and pairs ``s_hat, a_hat``, all drawn from ``D``.
        """
        for pair in ("plus", "hat"):
            batch[f"s_{pair}"], batch[f"a_{pair}"] = self.with_terminal_actions(
                batch[f"s_{pair}"], batch[f"a_{pair}"], policy
            )
        with autocast(batch["s"].device, self.config.precision):
            return self._update(batch, policy, generator)

    def _update(self, batch: dict, policy: PolicySampler, generator: torch.Generator | None) -> dict:
        if self.config.evaluator_loss == "td_infonce":
            return self._td_infonce_update(batch, policy, generator)
        return self._c_learning_update(batch, policy, generator)

    def _c_learning_update(self, batch: dict, policy: PolicySampler, generator: torch.Generator | None) -> dict:
        """E by C-learning's bootstrapped classifier plus the adversarial term, then G on E's odds."""
        g = self.discount
        s_t, a_t, s_t1, s = batch["s_t"], batch["a_t"], batch["s_t1"], batch["s"]
        future = self._future(batch["s_plus"], batch["a_plus"])
        hat = self._future(batch["s_hat"], batch["a_hat"])
        with torch.no_grad():
            a_t1 = policy(s_t1)
            a_s = policy(s) if self.config.condition == "state_action" else None
            next_pair = self._future(s_t1, a_t1)
            fake = self._sample_pair(s, generator)
            w_c = self.logits(s_t1, future, a_t1, target=True).exp().clamp(max=self.max_weight)
            w_d = self.logits(s, hat, a_s).exp().clamp(max=self.max_weight)
        n = len(s_t)
        # one evaluator call over the four (condition, pair) sets, each (n, ...), split back into four (n,) logits
        actions = None if a_s is None else torch.cat([a_t, a_t, a_s, a_s])
        z = self.logits(torch.cat([s_t, s_t, s, s]), torch.cat([next_pair, future, hat, fake]), actions)
        z_next, z_future, z_hat, z_fake = z.split(n)
        log_e, log_not_e = (lambda x: -F.softplus(-x)), (lambda x: -F.softplus(x))
        done = batch["done"]
        classifier = (
            self._next_weight(done) * log_e(z_next) + g * (1 - done) * w_c * log_e(z_future) + log_not_e(z_future)
        )
        adversarial = w_d * log_e(z_hat) + log_not_e(z_fake)
        e_loss = -classifier.mean() - self.config.lam * adversarial.mean()
        descend(self.e_opt, e_loss)
        g_loss = self._generator_loss(s, a_s, hat, w_d, generator)
        descend(self.g_opt, g_loss)
        self._update_target()
        return {"e_loss": e_loss.detach(), "g_loss": g_loss.detach(), "w_c": w_c.mean()}

    def _td_infonce_update(self, batch: dict, policy: PolicySampler, generator: torch.Generator | None) -> dict:
        """E by temporal-difference InfoNCE over the batch's first ``negatives`` future pairs, then (when G samples)
        G on E's logits less their log-mean-exp over the same pairs."""
        g, m = self.discount, self.config.negatives
        s_t, a_t, s_t1, done = batch["s_t"], batch["a_t"], batch["s_t1"], batch["done"]
        negatives = self._future(batch["s_plus"][:m], batch["a_plus"][:m])
        with torch.no_grad():
            a_t1 = policy(s_t1)
            next_pair = self._future(s_t1, a_t1)
            bootstrap = self._logits_over(s_t1, a_t1, negatives, target=True).softmax(1)
        z_next = self.logits(s_t, next_pair, a_t)
        z_negatives = self._logits_over(s_t, a_t, negatives)
        one_step = z_next - torch.cat([z_next[:, None], z_negatives], 1).logsumexp(1)
        bootstrapped = (bootstrap * z_negatives.log_softmax(1)).sum(1)
        e_loss = -(self._next_weight(done) * one_step + g * (1 - done) * bootstrapped).mean()
        descend(self.e_opt, e_loss)
        out = {"e_loss": e_loss.detach(), "bootstrap_size": (1 / bootstrap.pow(2).sum(1)).mean()}
        if self.config.sample_by == "generator":
            out["g_loss"] = self._normalised_generator_update(batch, policy, negatives, generator)
        self._update_target()
        return out

    def _normalised_generator_update(
        self, batch: dict, policy: PolicySampler, negatives: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        """One update of G on E's log-ratio estimate under ``td_infonce``: its logit less the log-mean-exp of its
        logits over ``negatives``, pairs of ``D``."""
        s, hat = batch["s"], self._future(batch["s_hat"], batch["a_hat"])
        with torch.no_grad():
            a_s = policy(s) if self.config.condition == "state_action" else None
            log_normaliser = self._logits_over(s, a_s, negatives).logsumexp(1) - math.log(len(negatives))
            w_d = (self.logits(s, hat, a_s) - log_normaliser).exp().clamp(max=self.max_weight)
        g_loss = self._generator_loss(s, a_s, hat, w_d, generator, log_normaliser)
        descend(self.g_opt, g_loss)
        return g_loss.detach()

    def _next_weight(self, done: torch.Tensor) -> torch.Tensor | float:
        """The one-step term's weight: ``1 - g``, or with ``terminal=absorbing`` the whole mass at a terminal."""
        g = self.discount
        return (1 - g) + g * done if self.config.terminal == "absorbing" else 1 - g

    def _update_target(self) -> None:
        if self.evaluator_target is not None:
            polyak_update(self.evaluator_target, self.evaluator, self.config.target_tau)

    def get_extra_state(self) -> dict:
        """Both optimisers' states: ``state_dict()`` holds them beside the weights."""
        return {"e": self.e_opt.state_dict(), "g": self.g_opt.state_dict()}

    def set_extra_state(self, state: dict) -> None:
        """Restore what :meth:`get_extra_state` returned."""
        self.e_opt.load_state_dict(state["e"])
        self.g_opt.load_state_dict(state["g"])


def idle_batch(
    tensors: dict[str, torch.Tensor],
    batch_size: int,
    generator: torch.Generator,
    rows: Callable[[int, int, torch.Generator], torch.Tensor] = row_indices,
    pair_rows: Callable[[int, int, torch.Generator], torch.Tensor] | None = None,
    pairs: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> dict:
    """One Idle batch from ``D`` (``obs``, ``action``, ``next_obs``, ``done`` tensors): four independent draws of
    ``batch_size`` row indices, the transitions ``t`` and states ``s`` by ``rows(batch_size, len(D), generator)``
    (uniform by default), the future pairs and the pairs ``s_hat`` by ``pair_rows`` (by default ``rows``), from
    ``pairs`` (states and actions) when given, else from ``D``'s rows."""
    size, pair_rows = len(tensors["obs"]), pair_rows or rows
    pair_obs, pair_action = pairs or (tensors["obs"], tensors["action"])
    t, future = rows(batch_size, size, generator), pair_rows(batch_size, len(pair_obs), generator)
    state, hat = rows(batch_size, size, generator), pair_rows(batch_size, len(pair_obs), generator)
    return {
        "s_t": tensors["obs"][t],
        "a_t": tensors["action"][t],
        "s_t1": tensors["next_obs"][t],
        "done": tensors["done"][t],
        "s_plus": pair_obs[future],
        "a_plus": pair_action[future],
        "s": tensors["obs"][state],
        "s_hat": pair_obs[hat],
        "a_hat": pair_action[hat],
    }


def make_idle(
    data_tensors: dict[str, torch.Tensor],
    discount: float,
    config: IdleConfig,
    generator: torch.Generator,
    terminated: Callable[[torch.Tensor], torch.Tensor] | None = None,
    expert_rows: int = 0,
) -> Idle:
    """An Idle learner of the occupancy of ``discount``, standardised on the data's states and actions, its weights
    drawn from ``generator``; ``terminated``, the environment's termination rule, ends composed samples; the first
    ``expert_rows`` rows of the data are ``D_E``'s."""
    obs, action = data_tensors["obs"], data_tensors["action"]
    stats = obs.mean(0), obs.std(0), action.mean(0), action.std(0)
    pairs = with_terminal_states(data_tensors) if config.terminal_pairs else (obs, action)
    idle = Idle(
        obs.shape[1],
        action.shape[1],
        discount,
        config,
        *stats,
        terminated=terminated,
        data=pairs,
        expert_rows=expert_rows,
    )
    idle = init_parameters(idle.to(obs.device), generator)
    if idle.evaluator_target is not None:
        idle.evaluator_target.load_state_dict(idle.evaluator.state_dict())
    return idle


def with_terminal_states(data_tensors: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``D``'s states and actions followed by its terminal states (the next states of its terminal transitions),
    whose actions are placeholders (zeros) that :meth:`Idle.with_terminal_actions` replaces by the policy's."""
    obs, action, done = data_tensors["obs"], data_tensors["action"], data_tensors["done"]
    ends = data_tensors["next_obs"][done > 0]
    return torch.cat([obs, ends]), torch.cat([action, action.new_zeros(len(ends), action.shape[1])])
