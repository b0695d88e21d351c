"""COMBO (Yu et al. 2021): the conservative model-based offline RL learner, and the true-reward COMBO agent.

The learner is SAC (from :mod:`offirl_bench.sac`) on batches mixing real
transitions of ``D`` with short policy rollouts in the learned dynamics
ensemble, plus the CQL(H)-style conservative term on model states. Its reward
is computed when a batch is drawn, from whatever reward function the agent
hands it: the true reward for COMBO, ``-cost`` for the IRL agents built on it
(:class:`ModelBasedAgent`).
"""

from __future__ import annotations

import copy
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import torch

from baselines.common import TorchAgent, actor_for, data_dims, row_indices
from baselines.dynamics import DynamicsConfig, Precision, cached_dynamics, rollout_error
from baselines.termination import termination_fn
from offirl_bench.buffer import RingBuffer
from offirl_bench.config import AT_LEAST_ONE, DISCOUNT, FRACTION, NON_NEGATIVE, POSITIVE, Bound
from offirl_bench.data import OfflineData, Transitions
from offirl_bench.logger import Logger
from offirl_bench.nn import polyak_update
from offirl_bench.sac import SAC, SACConfig
from offirl_bench.tasks import env_family

RewardFn = Callable[[dict[str, torch.Tensor]], torch.Tensor]
BETA_BY_ENV = {"Hopper": 5.0, "Ant": 5.0, "HalfCheetah": 1.0}


@dataclass
class LearnerConfig:
    """The COMBO learner: SAC on batches mixing real and model rows, with the conservative critic term."""

    hidden: int = 64
    """Units per hidden layer of the actor and critics (paper: 64)."""
    layers: int = 3
    """Hidden layers of the actor and critics (paper: 3)."""
    lr: float = 1e-4
    """Learning rate of actor, critics and temperature (paper: 1e-4; the standard budget uses 3e-4)."""
    actor_lr: float = -1.0
    """Learning rate of the actor; negative: ``lr`` (OfflineRL-Kit's COMBO: 1e-4, critics at 3e-4)."""
    actor_lr_decay: Literal["constant", "cosine"] = "constant"
    """``cosine``: the actor's learning rate falls along a half cosine to 0 at the run's last update
    (OfflineRL-Kit's COMBO); ``constant``: it stays (the paper). ORIL's and TGR's ``standard`` budgets set it; COMBO
    and CAMERON keep the constant rate. The evidence on hopper-mixed is in
    :class:`~baselines.oril.ORILConfig`, :class:`~baselines.tgr.TGRConfig` and
    :class:`~baselines.cameron.CameronConfig` (``leaderboard/diagnostics/README.md``, ``actor-cosine/``)."""
    policy_average: float = 0.0
    """Decay of a running (Polyak) average of the actor's weights that is the policy the agent acts with and is
    scored on, e.g. 0.999 (an average over about the last 1000 updates); 0: the actor itself (the paper). Training
    and model rollouts always use the actor itself."""
    compile_critics: bool = False
    """``torch.compile`` the critics' forward pass (inductor fuses the layer norm and activations around the
    matrix products, which take most of an update's time in small kernels); on in the standard budget. It changes
    no result beyond the order of floating-point sums (as a thread count does), but over a run that order is
    enough to move a score: ORIL's seed 0 on hopper-mixed ended at 59.7 with eager critics and at 41.0 with
    compiled ones, while a rerun with eager critics repeats the eager record's first 1500 updates bit for bit
    (``leaderboard/diagnostics/README.md``, "policy-average"). Where no compiler is there (a C++
    compiler on the CPU, Triton on CUDA), it warns once and the critics run eagerly. Measured: 1.23x the
    learner's updates per second (median ratio over 12 interleaved blocks of 15 standard updates, one thread,
    beside two runs; the ratios spread 0.99-1.82; issue 12's note of session 17); the first updates wait 20-30 s
    for the compile."""
    critic_layer_norm: bool = False
    """Layer normalisation in the critics' hidden layers, which bounds how far Q can extrapolate off the data
    (Ball et al. 2023, RLPD); off in the paper and in COMBO, on in the standard budget (issue 12's curves: with it,
    ORIL's Q stays bounded past 60k updates where it diverged without)."""
    batch_size: int = 512
    """Transitions per critic batch (paper: 512)."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak factor of the target critics per update (SAC's and COMBO's 0.005). Q's targets move about ``tau``
    of the way per update, so a value ``1 / (1 - gamma)`` steps deep takes on the order of
    ``1 / ((1 - gamma) * tau)`` updates to settle."""
    real_fraction: float = 0.5
    """Fraction ``f`` of each batch drawn from the data; the rest from model rollouts."""
    expert_fraction: float = -1.0
    """Share of the batch's real rows drawn from the expert demonstrations ``D_E``; negative: none set apart, the
    real rows are uniform over ``D`` (COMBO's and the paper's rule; the 10 expert episodes are then about 0.5% of
    the real rows on the mixed tasks). The standard budget sets 0.25: with it, COMBO on hopper-medium and ORIL on
    hopper-mixed reach the expert's level by 100k updates (``leaderboard/diagnostics/README.md``)."""
    beta: float = -1.0
    """Weight of the conservative term; negative means the paper's value for the environment (5 Hopper/Ant,
    1 HalfCheetah)."""
    cql_samples: int = 10
    """Sampled actions per state for each of the three sets in the conservative logsumexp."""
    rollout_horizon: int = 5
    """Steps of each model rollout."""
    rollout_batch: int = 2_000
    """Model rollouts started each round."""
    rollout_start_share: float = 0.0
    """Share of each round's model rollouts that start from the episode starts of ``D`` (the states every
    evaluation episode starts from); the rest start from uniform states of ``D``. 0: all uniform (COMBO and the
    paper), where an episode start is one state in about 340 on hopper-medium, so the policy's first steps are
    rarely rolled out and the critic's values there are extrapolated (issue 12's critic probe of session 21).
    Measured at 0.1 (COMBO, hopper-medium, seeds 1 and 2, standard budget, 5k-60k updates;
    ``leaderboard/diagnostics/rollout-start-share/``): the curve's mean score rose from 5.7 / 5.4 to 14.2 / 16.6
    and its points whose episodes end within 50 steps fell from 9 / 7 to 4 / 3 of 12, but it still swings, and the
    critic now overvalues the policy's states 10-30 steps in (Q 166-214 where 33-9 is realised)."""
    rollout_start_horizon: int = 0
    """Steps of the rollouts that start from episode starts (``rollout_start_share``); 0: ``rollout_horizon``.
    Longer ones follow the policy's own early trajectory to where it falls. Measured at 50 with
    ``rollout_start_share=0.1`` (standard budget; ``leaderboard/diagnostics/rollout-start-share/``): COMBO on
    hopper-medium, seeds 0 / 1 / 2, finals -0.4 / 95.3 / 54.8 (mean 49.9) against the standard records' 57.0 /
    10.1 / -0.3 (22.3), mean curve point 14.8 / 41.4 / 47.8 against 18.9 / 9.2 / 7.1, and 8 / 1 / 1 of 20 curve
    points with episodes ending within 50 steps on average against 10 / 13 / 11; ORIL on hopper-mixed, seed 0,
    final 12.0 against 59.7, where an episode start is already one state in 42. Not a default: it helps COMBO on
    average but collapses its best standard seed, and harms ORIL."""
    conservative_start_rollouts: bool = True
    """Whether the model rows of the rollouts from episode starts (``rollout_start_share``) are among the states
    whose Q the conservative term pushes down; True: every model row is (COMBO's rule). False keeps them for the
    critic's Bellman backups only. Why it is a field: with ``rollout_start_share=0.1`` and
    ``rollout_start_horizon=50``, COMBO's seed 0 on hopper-medium collapsed to a policy that falls after 7 steps,
    whose critic valued the episode start at -43 where 4.9 is realised and every action there below the data's
    (``leaderboard/diagnostics/README.md``, ``rollout-start-share/``): at the starts the model buffer holds many
    rows and the real rows few, so the push-down is not balanced there by any push-up. Measured with
    ``rollout_start_share=0.1 rollout_start_horizon=50`` (standard budget, from a worktree at 7ff5b44): seeds 0 / 1
    / 2 ended at 101.4 / 87.6 / 101.7, where with the push-down they ended at -0.4 / 95.3 / 54.8 (means 96.9
    against 49.9); the curves still swing (seed 0: 31.1 at 90k). Without the push-down the policy can exploit the model
    there: seed 2's 25k checkpoint fell after 15 steps while the model kept it up 261-290 (``model_on_policy``).
    On the learned costs (hopper-mixed, seed 0, the same three fields, from a worktree at 02a7bbe) it did not lift
    the run: ORIL ended at 30.9 (then standard 59.7; curve mean 36.2 against 28.5), TGR at 96.4 (then standard
    19.6; curve mean 33.9 against 37.3, with every episode ending within 22 steps from 25k to 45k), one seed each."""
    rollout_every: int = 250
    """Learner updates between rollout rounds (0: the agent rolls out itself, as CAMERON does)."""
    rollout_retain: int = 5
    """Rounds of rollouts kept in the model buffer."""
    precision: Precision = "float32"
    """``float32``, or ``bfloat16`` for the learner's actor and critics and the cost network (autocast; float32
    weights, optimiser state and losses). The ensemble has its own, ``dynamics.precision``, and CAMERON's Idle
    ``idle.precision``. Not a default: its speed depends on the CPU (``offirl-bench bench``: 1.62x float32's
    updates per second on an AMD EPYC with AVX-512 bfloat16 units, a tenth on an AVX2 machine), and at the
    standard budget it did not keep COMBO's score: with both precisions in bfloat16, hopper-medium seeds 0-2 ended
    at 28.4 / 91.9 / 36.3 (mean 52.2, last five curve points 52.4) against float32's 101.4 / 87.6 / 101.7 (96.9,
    69.1), though a run alone on 2 cores took 33.2 minutes against 42.2 (``leaderboard/diagnostics/README.md``,
    ``bfloat16-standard/``)."""

    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(
            ("hidden", "layers", "batch_size", "cql_samples", "rollout_horizon", "rollout_batch", "rollout_retain"),
            AT_LEAST_ONE,
        ),
        "rollout_every": NON_NEGATIVE,
        "rollout_start_horizon": NON_NEGATIVE,
        "lr": POSITIVE,
        "actor_lr": Bound(-1),
        "policy_average": Bound(0, 1, high_open=True),
        "gamma": DISCOUNT,
        "tau": Bound(0, 1, low_open=True),
        "real_fraction": FRACTION,
        "rollout_start_share": FRACTION,
        "beta": Bound(-1),
        "expert_fraction": Bound(-1, 1),
    }


@dataclass
class ComboConfig:
    """The COMBO learner, its dynamics ensemble and the run's length (shared by COMBO, ORIL, TGR and CAMERON;
    COMBO's ``standard`` budget adds the fields of :class:`TrueRewardComboConfig`).

    The ``standard`` budget (100k learner updates, a quarter of the real rows from ``D_E``, layer-normalised
    critics, a curve point every 5k) comes from issue 12's curves (``leaderboard/curves/README.md``,
    ``leaderboard/diagnostics/README.md``). There, COMBO (true reward, hopper-medium, seed 0) was at 93-107 from
    50k to 100k updates and ended at 101.9. ORIL (hopper-mixed) ended at 7.9 / 106.4 / 99.7 over seeds 0-2,
    and its long curve held the expert's level from 100k. One ORIL run took 41.2 minutes on 2 quiet cores. The
    old standard (20k updates, uniform real rows, plain critics) left every curve short of its level. Those figures
    are on the earlier (torch-arithmetic) datasets. On the portable ones, CAMERON's seed 0 at this standard,
    carried on to 200k (``leaderboard/curves/``, session 52), averaged 65.4 over its curve points at 105-200k
    against 52.5 at 55-100k, so by the rule written before it ran it had flattened by 100k. And COMBO on
    hopper-medium ended at 57.0 / 10.1 / -0.3 over seeds 0-2 (best 104.5 / 79.0 / 37.9; now
    ``leaderboard/diagnostics/combo-uniform-starts/``), swinging between neighbouring curve points as the
    learned-cost agents do, and seed 2 alone took 49.3 minutes on 2 quiet cores. On its final policy, which falls
    after 12 steps, the critics read 252-379 where the realised return is 7 to -0.65
    (``baselines.experiments.critic_on_policy``).

    On Ant the ``standard`` budget also sets ``dynamics.nll_beta=0.5`` (beta-NLL; a per-environment setting, as
    the paper's beta is) for every agent on this learner, so that this setting makes no difference between CAMERON
    and ORIL or TGR. With MOPO's plain NLL the Ant ensemble leaves the joint-velocity changes unfitted (error 0.98 of
    their variance; 0.014 at beta 0.5) and misses the control cost. The policies learnt on it: COMBO (true
    reward) collapsed to -51.0 and reached 27.7 ± 7.1 over three seeds with beta 0.5
    (:class:`TrueRewardComboConfig`); CAMERON (seed 0) ended at 4.5 (last five curve points 6.6, best 17.1), and
    with beta 0.5 at 27.8 (last five 29.1, best 30.7 at 90k, every final episode 1000 steps), where BC scores
    30.1 ± 12.0 (``leaderboard/diagnostics/README.md``, ``dynamics-nll-beta/``). ORIL and TGR have no Ant runs.
    HalfCheetah and Hopper keep MOPO's NLL, where it was not the failure.
    """

    ENV_BUDGETS: ClassVar[dict] = {"standard": {"Ant": {"dynamics.nll_beta": 0.5}}}

    learner: LearnerConfig = field(default_factory=LearnerConfig)
    """The COMBO learner (``learner.lr``, ``learner.beta``, ...)."""
    dynamics: DynamicsConfig = field(default_factory=lambda: DynamicsConfig(max_epochs=20))
    """The dynamics ensemble and its training (``dynamics.members``, ``dynamics.lr``, ...)."""
    updates: int = 20_000
    """Learner updates in all (the same for COMBO, ORIL, TGR and CAMERON at each budget)."""
    log_every: int = 500
    """Updates between metric rows."""
    checkpoint_every: int = 5_000
    """Updates between resumable checkpoints."""
    eval_every: int = 2_000
    """Learner updates between learning-curve points (the suite's evaluator on the task's protocol; 0: none)."""
    model_error_starts: int = 100
    """Start states of the 5-step model-error check against the real simulator (0 skips it)."""
    model_estimate_starts: int = 100
    """Episode starts of ``D`` from which each curve point rolls the acting policy out in the learned model, for
    the offline estimates beside the simulator's score (:meth:`ModelBasedAgent.curve_estimates`; 0: none)."""
    model_estimate_horizon: int = 300
    """Steps of each of those rollouts (Hopper's failing policies of issue 12 fall after about 300)."""

    BUDGETS: ClassVar[dict] = {
        "smoke": {
            "learner.hidden": 16,
            "learner.layers": 2,
            "learner.batch_size": 64,
            "learner.cql_samples": 2,
            "learner.rollout_batch": 32,
            "learner.rollout_every": 10,
            "updates": 30,
            "log_every": 10,
            "checkpoint_every": 15,
            "dynamics.members": 3,
            "dynamics.elites": 2,
            "dynamics.hidden": 16,
            "dynamics.layers": 2,
            "dynamics.updates_per_epoch": 10,
            "dynamics.max_epochs": 2,
            "model_error_starts": 5,
            "model_estimate_starts": 8,
            "model_estimate_horizon": 20,
            "eval_every": 0,
        },
        "standard": {
            "learner.lr": 3e-4,
            "updates": 100_000,
            "learner.expert_fraction": 0.25,
            "learner.critic_layer_norm": True,
            "learner.compile_critics": True,
            "eval_every": 5_000,
        },
        "paper": {
            "updates": 750_000,
            "dynamics.max_epochs": 200,
            "learner.rollout_batch": 50_000,
            "learner.rollout_every": 1_000,
            "eval_every": 25_000,
        },
    }
    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(("log_every", "checkpoint_every"), AT_LEAST_ONE),
        **dict.fromkeys(
            ("updates", "eval_every", "model_error_starts", "model_estimate_starts", "model_estimate_horizon"),
            NON_NEGATIVE,
        ),
    }


@dataclass
class TrueRewardComboConfig(ComboConfig):
    """The COMBO agent's config: :class:`ComboConfig` with a ``standard`` budget of its own, which adds model
    rollouts from the episode starts of ``D`` (a tenth of each round's, 50 steps each) and leaves their rows out of
    the conservative push-down. ORIL, TGR and CAMERON keep :class:`ComboConfig`'s: on ORIL (hopper-mixed, seed 0)
    the start rollouts ended at 12.0 against 59.7 (``leaderboard/diagnostics/README.md``, ``rollout-start-share/``).

    Why, on hopper-medium (COMBO's three seeds, standard budget otherwise; ``leaderboard/diagnostics/README.md``):
    the standard critics overvalued the episode starts of policies that fall (Q 204-252 where 7-10 is realised),
    because uniform 5-step rollouts start at an episode start once in about 340 states. Rollouts from the starts
    fixed seeds 1 and 2 (95.3 / 54.8 against 10.1 / -0.3) but collapsed seed 0 (-0.4 against 57.0), whose critic
    the push-down on the start rows held below every action's realised value. Without that push-down, seeds 0 and
    2 ended at 101.4 and 101.7 and seed 1 at 87.6 (mean 96.9; ``rollout-start-share/``, relabelled into
    ``leaderboard/results/``), and fresh seeds 3 and 4, run after the fields were chosen, at 85.9 and 36.1. The
    records of the shared standard moved to ``leaderboard/diagnostics/combo-uniform-starts/``.

    On Ant the ``standard`` budget also sets ``dynamics.nll_beta=0.5``, as :class:`ComboConfig`'s does for every
    agent on this learner. Why (COMBO, ant-mixed, seed 0; ``leaderboard/diagnostics/README.md``, ``ant-mixed``):
    with MOPO's plain NLL the ensemble leaves Ant's joint-velocity changes unfitted (error 0.98 of their
    variance) and misses the control cost, and the policy learnt on it collapses to -51.0 (now
    ``leaderboard/diagnostics/combo-ant-plain-nll/``) by pressing its actions to the bounds, where the model pays
    +0.9 per step and the simulator -1.9 to -2.8; a 30-epoch ensemble collapses as well (-65.1). With beta-NLL
    at 0.5 the velocity error falls to 0.014 of their variance, the model's reward sees the control cost, and the
    run ended at 33.1 (all ten episodes 1000 steps; no curve point below 8.6) against BC's 30.1. Seeds 1 and 2,
    run under the setting afterwards, ended at 17.8 and 32.4 with no collapse (every curve point of the three
    seeds between 3.7 and 33.1): 27.7 ± 7.1 over three seeds, level with BC (30.1 ± 12.0). The weighted bound
    term (``dynamics.bounds_weight=nll_beta``) lengthens the model rollouts from 7 to 36-58 steps and does not
    help (seed 0: 29.0, last five 22.8), so the Ant setting keeps MBPO's constant term.
    """

    BUDGETS: ClassVar[dict] = {
        **ComboConfig.BUDGETS,
        "standard": {
            **ComboConfig.BUDGETS["standard"],
            "learner.rollout_start_share": 0.1,
            "learner.rollout_start_horizon": 50,
            "learner.conservative_start_rollouts": False,
        },
    }


def sac_config(config: LearnerConfig) -> SACConfig:
    """The SAC hyper-parameters of a COMBO learner's config."""
    return SACConfig(
        hidden=config.hidden,
        layers=config.layers,
        actor_lr=config.actor_lr if config.actor_lr > 0 else config.lr,
        critic_lr=config.lr,
        alpha_lr=config.lr,
        gamma=config.gamma,
        tau=config.tau,
        critic_layer_norm=config.critic_layer_norm,
        precision=config.precision,
    )


def marked_from_start(rows: dict, from_start: bool) -> dict:
    """``rows`` of a model rollout with the ``from_start`` mark (1 on every row or on none)."""
    return {**rows, "from_start": torch.full_like(rows["done"], float(from_start))}


class ComboLearner:
    """SAC on mixed real and model batches with COMBO's conservative critic term."""

    def __init__(
        self,
        config: LearnerConfig,
        real: Transitions,
        dynamics,
        env_id: str,
        action_low,
        action_high,
        generator: torch.Generator,
        device: torch.device,
        expert_rows: int = 0,
        total_updates: int = 0,
    ):
        """``real`` is ``D`` with its first ``expert_rows`` rows the expert's (as :meth:`OfflineData.all` puts them);
        ``total_updates`` is the run's length, over which ``actor_lr_decay`` decays."""
        self.config, self.dynamics, self.generator, self.device = config, dynamics, generator, device
        self.expert_rows = expert_rows
        obs_dim, act_dim = real.obs.shape[1], real.action.shape[1]
        sac = SAC(obs_dim, act_dim, sac_config(config), torch.as_tensor(action_low), torch.as_tensor(action_high))
        self.sac = sac.to(device).reset_parameters(generator)
        if config.compile_critics:
            self.sac.compile_critics(device)
        self.actor_schedule = actor_schedule(self.sac.actor_opt, config.actor_lr_decay, total_updates)
        averaged = config.policy_average > 0
        self.policy = copy.deepcopy(self.sac.actor).requires_grad_(False) if averaged else self.sac.actor
        """The actor the agent acts with: the actor itself, or its running average (``policy_average``)."""
        self.real = {
            "obs": torch.as_tensor(real.obs, device=device),
            "action": torch.as_tensor(real.action, device=device),
            "next_obs": torch.as_tensor(real.next_obs, device=device),
            "done": torch.as_tensor(real.terminated, dtype=torch.float32, device=device),
        }
        self.episode_starts = torch.as_tensor(real.episode_starts, device=device)
        """The first state of every episode of ``D``."""
        if real.reward is not None:
            self.real["true_reward"] = torch.as_tensor(real.reward, device=device)
        self.start_horizon = config.rollout_start_horizon or config.rollout_horizon
        """Steps of the rollouts from episode starts."""
        from_starts = self.rollouts_from_starts()
        per_round = (config.rollout_batch - from_starts) * config.rollout_horizon + from_starts * self.start_horizon
        capacity = per_round * config.rollout_retain
        shapes = {"obs": (obs_dim,), "action": (act_dim,), "next_obs": (obs_dim,), "done": (), "true_reward": ()}
        if not config.conservative_start_rollouts:
            shapes["from_start"] = ()  # 1 on the rows of rollouts from episode starts
        self.model_buffer = RingBuffer(capacity, shapes, device)
        self.terminated = termination_fn(env_id)
        self.beta = config.beta if config.beta >= 0 else BETA_BY_ENV.get(env_family(env_id), 5.0)
        low = torch.as_tensor(action_low, dtype=torch.float32, device=device)
        high = torch.as_tensor(action_high, dtype=torch.float32, device=device)
        self.action_low, self.action_range = low, high - low
        self.uniform_log_density = -torch.log(high - low).sum()
        self.updates = 0

    def random_states(self, n: int) -> torch.Tensor:
        """``n`` states drawn uniformly from ``D``."""
        idx = torch.randint(len(self.real["obs"]), (n,), generator=self.generator, device=self.device)
        return self.real["obs"][idx]

    def rollouts_from_starts(self) -> int:
        """How many of a round's rollouts start from episode starts (``rollout_start_share``)."""
        return int(round(self.config.rollout_batch * self.config.rollout_start_share))

    def rollout_starts(self) -> tuple[torch.Tensor, torch.Tensor]:
        """A round's start states: uniform states of ``D``, then :meth:`rollouts_from_starts` of its episode
        starts."""
        from_starts = self.rollouts_from_starts()
        uniform = self.random_states(self.config.rollout_batch - from_starts)
        idx = torch.randint(len(self.episode_starts), (from_starts,), generator=self.generator, device=self.device)
        return uniform, self.episode_starts[idx]

    @torch.no_grad()
    def simulate(self, starts: torch.Tensor, horizon: int) -> dict[str, torch.Tensor]:
        """Roll the current policy out in the model from ``starts``; rows of every step while not terminated,
        with ``t`` (the step index) and ``rollout`` (the start's index)."""
        obs, rows = starts, []
        rollout = torch.arange(len(starts), device=self.device)
        for t in range(horizon):
            action, _ = self.sac.actor.sample(obs, self.generator)
            row = self.model_step(obs, action, self.generator)
            rows.append({**row, "t": torch.full((len(obs),), t, device=self.device), "rollout": rollout})
            living = row["done"] == 0
            obs, rollout = row["next_obs"][living], rollout[living]
            if len(obs) == 0:
                break
        return {k: torch.cat([r[k] for r in rows]) for k in rows[0]}

    @torch.no_grad()
    def policy_rollout(self, starts: torch.Tensor, horizon: int, generator: torch.Generator) -> dict:
        """The acting policy's deterministic rollouts in the model from ``starts``, stacked ``(step, start, ...)``:
        the rows :meth:`model_step` gives, plus ``alive`` (1 up to and including a row's terminating step, 0 after;
        a terminated row stops moving, and the rollouts end early once every row has terminated)."""
        obs, alive, steps = starts, torch.ones(len(starts), device=self.device), []
        for _ in range(horizon):
            row = self.model_step(obs, self.policy.deterministic(obs), generator)
            steps.append({**row, "alive": alive})
            alive = alive * (1 - row["done"])
            if not alive.any():
                break
            obs = torch.where(alive[:, None] > 0, row["next_obs"], obs)
        return {k: torch.stack([step[k] for step in steps]) for k in steps[0]}

    def model_step(self, obs: torch.Tensor, action: torch.Tensor, generator: torch.Generator) -> dict:
        """One model step of ``action`` from ``obs``: the row ``obs, action, next_obs, done`` (as a float) and
        ``true_reward`` (the model's reward head; zeros for a model without one)."""
        next_obs, reward = self.dynamics.step(obs, action, generator)
        reward = reward if reward is not None else torch.zeros(len(obs), device=self.device)
        done = self.terminated(next_obs).float()
        return {"obs": obs, "action": action, "next_obs": next_obs, "done": done, "true_reward": reward}

    def rollout(self, starts: torch.Tensor | None = None) -> None:
        """A round of policy rollouts in the model (from :meth:`rollout_starts` by default) into the model buffer."""
        horizon = self.config.rollout_horizon
        if starts is not None:
            rounds = [marked_from_start(self.simulate(starts, horizon), False)]
        elif self.start_horizon == horizon:  # one rollout over all starts: the draws of the runs made before
            uniform, from_starts = self.rollout_starts()
            rows = self.simulate(torch.cat([uniform, from_starts]), horizon)
            rounds = [{**rows, "from_start": (rows["rollout"] >= len(uniform)).float()}]
        else:
            uniform, from_starts = self.rollout_starts()
            rounds = [
                marked_from_start(self.simulate(uniform, horizon), False),
                marked_from_start(self.simulate(from_starts, self.start_horizon), True),
            ]
        for rows in rounds:
            self.model_buffer.add({k: rows[k] for k in self.model_buffer.data})

    def update(self, reward_fn: RewardFn) -> dict[str, torch.Tensor]:
        """One learner update; rolls out first when a round is due."""
        if self.config.rollout_every and self.updates % self.config.rollout_every == 0:
            self.rollout()
        n_real = int(round(self.config.batch_size * self.config.real_fraction))
        real = self.sample_real(n_real)
        fake = self.model_buffer.sample(self.config.batch_size - n_real, self.generator)
        batch = {k: torch.cat([real[k], fake[k]]) for k in ("obs", "action", "next_obs", "done")}
        if "true_reward" in real:
            batch["true_reward"] = torch.cat([real["true_reward"], fake["true_reward"]])
        if "from_start" in fake:
            batch["from_start"] = torch.cat([torch.zeros(n_real, device=self.device), fake["from_start"]])
        batch["reward"] = reward_fn(batch)
        self._n_real = n_real
        self.updates += 1
        metrics = self.sac.update(batch, critic_regulariser=self.conservative_term, generator=self.generator)
        self.actor_schedule.step()
        if self.policy is not self.sac.actor:
            polyak_update(self.policy, self.sac.actor, 1 - self.config.policy_average)
        return metrics

    def sample_real(self, n: int) -> dict[str, torch.Tensor]:
        """``n`` real rows: uniform over ``D``, or with ``expert_fraction`` of them from ``D_E``."""
        size = len(self.real["obs"])
        idx = row_indices(n, size, self.generator, self.expert_rows, self.config.expert_fraction)
        return {k: v[idx] for k, v in self.real.items()}

    def conservative_term(self, sac: SAC, batch: dict, q: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """``beta * (logsumexp_a Q(s_model, a) - mean Q(s, a)_data)`` per critic, summed (CQL(H)); the mean over
        model states leaves out the rows of rollouts from episode starts where the batch marks them
        (``from_start``, under ``conservative_start_rollouts=False``)."""
        n, samples = self._n_real, self.config.cql_samples
        model_obs, model_next = batch["obs"][n:], batch["next_obs"][n:]
        m = len(model_obs)
        obs_rep = model_obs.repeat_interleave(samples, 0)
        with torch.no_grad():
            uniform = self.action_low + self.action_range * torch.rand(
                (m * samples, self.action_range.shape[0]), generator=self.generator, device=self.device
            )
            pi_now, logp_now = sac.actor.sample_repeated(model_obs, samples, self.generator)
            pi_next, logp_next = sac.actor.sample_repeated(model_next, samples, self.generator)
        states = torch.cat([obs_rep, obs_rep, obs_rep])
        actions = torch.cat([uniform, pi_now, pi_next])
        # q_all: (critic 2, source 3: uniform / pi(s) / pi(s'), model state m, action sample)
        q_all = sac.q_values(states, actions).view(2, 3, m, samples)
        log_density = torch.stack([self.uniform_log_density.expand(m * samples), logp_now, logp_next]).view(
            1, 3, m, samples
        )
        # importance-corrected Q, every source's samples side by side per state: (2, m, 3 * samples)
        corrected = (q_all - log_density).permute(0, 2, 1, 3).reshape(2, m, 3 * samples)
        pushed_up = self.mean_over_model_states(torch.logsumexp(corrected, dim=-1), batch)  # per critic: (2,)
        pushed_down = q[:, :n].mean(-1)  # cql_real_q: Q on the batch's real rows, per critic: (2,)
        gap = pushed_up - pushed_down
        return self.beta * gap.sum(), {"cql_gap": gap.detach().mean()}

    def mean_over_model_states(self, values: torch.Tensor, batch: dict) -> torch.Tensor:
        """The mean of ``values`` (critic, model state) over the model states the conservative term pushes down:
        all of them, or those not marked ``from_start`` in ``batch``."""
        if "from_start" not in batch:
            return values.mean(-1)
        kept = 1 - batch["from_start"][self._n_real :]
        return (values * kept).sum(-1) / kept.sum().clamp(min=1)

    def state_dict(self) -> dict:
        """Everything needed to resume the learner: weights and optimisers, model buffer, generator, counter."""
        return {
            "sac": self.sac.state_dict(),
            "buffer": self.model_buffer.state_dict(),
            "generator": self.generator.get_state(),
            "updates": self.updates,
            "actor_schedule": self.actor_schedule.state_dict(),
            "policy": self.policy.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.sac.load_state_dict(state["sac"])
        self.model_buffer.load_state_dict(state["buffer"])
        self.generator.set_state(state["generator"])
        self.updates = state["updates"]
        self.actor_schedule.load_state_dict(state["actor_schedule"])
        self.policy.load_state_dict(state["policy"])


def actor_schedule(optimiser: torch.optim.Optimizer, decay: str, total_updates: int):
    """The actor's learning-rate schedule, stepped once per update: constant, or a half cosine to 0 over
    ``total_updates``."""
    if decay == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimiser, lambda _: 1.0)
    if total_updates < 1:
        raise ValueError("a cosine learning-rate decay needs the run's length (total_updates)")
    return torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=total_updates)


class ModelBasedAgent(TorchAgent):
    """Base of the agents trained by the COMBO learner: the pieces their ``fit`` is written with, and no steps.

    :meth:`start_learner` makes the run's generator, the dynamics ensemble (cached) and the learner on it;
    :meth:`train_learner` runs learner updates to ``config.updates`` on a reward function, logging and
    checkpointing the agent's :meth:`state_dict`. Each agent's ``fit`` calls them in its algorithm's order.
    """

    Config = ComboConfig

    def build(self, dims: dict, generator: torch.Generator) -> None:
        """The actor of a saved agent."""
        self.actor = actor_for(dims, self.config.learner.hidden, self.config.learner.layers, generator)

    def modules(self) -> dict:
        """The actor."""
        return {"actor": self.actor}

    def curve_policies(self) -> dict:
        """The raw actor, scored at each curve point beside the running average the agent acts with when
        ``learner.policy_average`` is on (training is the same either way, so one run's curve shows what the
        average changes); nothing otherwise."""
        learner = getattr(self, "learner", None)
        if learner is None or learner.policy is learner.sac.actor:
            return {}
        return {"actor": functools.partial(self.act_with, learner.sac.actor)}

    def start_learner(self, data: OfflineData, logger: Logger, *, with_reward: bool) -> torch.Generator:
        """The run's generator, the dynamics ensemble (with a reward head if ``with_reward``; cached) with its
        quality report, and the COMBO learner on ``D``; returns the generator."""
        self.dims, generator = data_dims(data), self.make_generator()
        everything = data.all()
        started = time.perf_counter()
        self.model, self.model_report = cached_dynamics(
            everything,
            data.env_id,
            self.config.dynamics,
            with_reward,
            self.seed,
            self.device,
            use_cache=logger.use_cache,
            logger=logger,
        )
        if self.config.model_error_starts > 0:
            self.model_report["rollout_error"] = rollout_error(
                self.model, everything, data.env_id, starts=self.config.model_error_starts, seed=self.seed
            )
        self.model_report["wall_s"] = time.perf_counter() - started
        self.learner = ComboLearner(
            self.config.learner,
            everything,
            self.model,
            data.env_id,
            data.action_low,
            data.action_high,
            generator,
            self.device,
            expert_rows=len(data.expert),
            total_updates=self.config.updates,
        )
        self.actor = self.learner.policy
        self.episode_starts = self.learner.episode_starts
        return generator

    def learner_reward(self) -> RewardFn:
        """The reward the learner is trained on (the agent's own: true or learned)."""
        raise NotImplementedError

    def curve_estimates(self) -> dict[str, float]:
        """Offline estimates of the acting policy for a curve point, from rollouts in the learned model alone (no
        simulator, and no reward beyond the agent's own): :meth:`rollout_estimates` of deterministic rollouts of
        ``model_estimate_horizon`` steps from ``model_estimate_starts`` episode starts of ``D``. Every call draws
        the same starts and model noise, so curve points differ only by their policy."""
        n = self.config.model_estimate_starts
        if not n or getattr(self, "learner", None) is None:
            return {}
        generator = torch.Generator(device=self.device).manual_seed(self.seed)
        pick = torch.randperm(len(self.episode_starts), generator=generator, device=self.device)[:n]
        rows = self.learner.policy_rollout(self.episode_starts[pick], self.config.model_estimate_horizon, generator)
        return self.rollout_estimates(rows)

    def rollout_estimates(self, rows: dict[str, torch.Tensor]) -> dict[str, float]:
        """``model_value``: the mean discounted return under :meth:`learner_reward` (a termination's absorbing
        reward included, where the reward has one); ``model_length``: the mean steps up to the model's
        termination."""
        steps, starts = rows["alive"].shape
        reward = self.learner_reward()({k: v.flatten(0, 1) for k, v in rows.items()}).view(steps, starts)
        discount = self.config.learner.gamma ** torch.arange(steps, device=self.device).unsqueeze(1)
        return {
            "model_value": (rows["alive"] * discount * reward).sum(0).mean().item(),
            "model_length": rows["alive"].sum(0).mean().item(),
        }

    def train_learner(self, reward: RewardFn, logger: Logger) -> None:
        """Learner updates on ``reward`` up to ``config.updates``, logging metrics and checkpointing."""
        bar = logger.progress(self.config.updates, type(self).__name__, initial=self.learner.updates)
        while self.learner.updates < self.config.updates:
            metrics = self.learner.update(reward)
            step = self.learner.updates
            if step % self.config.log_every == 0:
                logger.log(step, {k: v.item() for k, v in metrics.items()})
            if step % self.config.checkpoint_every == 0:
                logger.save_checkpoint(self.state_dict())
            bar.update(1)
        bar.close()

    def state_dict(self) -> dict:
        """What resumes the run: the learner (weights, optimisers, model buffer, generator, update count)."""
        return {"learner": self.learner.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.learner.load_state_dict(state["learner"])

    def run_extras(self) -> dict:
        """Update counts and the dynamics ensemble's quality."""
        return {"updates": self.learner.updates, "dynamics": self.model_report, "beta": self.learner.beta}


def true_reward(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Dataset rewards on real rows, the model's reward head on model rows."""
    return batch["true_reward"]


class COMBO(ModelBasedAgent):
    """COMBO with the true reward: the upper bound (it sees rewards, unlike the IRL agents)."""

    uses_true_reward = True
    Config = TrueRewardComboConfig

    def learner_reward(self) -> RewardFn:
        """The true reward (the model's reward head on model rows)."""
        return true_reward

    def fit(self, data: OfflineData, *, logger: Logger) -> None:
        """COMBO (``docs/ALGORITHMS.md``, "COMBO"): the dynamics ensemble with a reward head, then the
        conservative learner on the true reward."""
        self.start_learner(data, logger, with_reward=True)
        self.resume(logger)
        self.train_learner(self.learner_reward(), logger)
