"""Probes of Idle on a mixed task (issue 13), beside the idle-mmd experiment's own measurement.

``pool POLICY UPDATES [FIELD=VALUE ...]``: trains Idle (the session-8 setting, plus the fields given) for one policy
at g 0.9, then measures E's resampled pairs with pools of 1024 to 65536 pairs of ``D`` (four pools each), and the
data marginal over five draws: does the resampling baseline's level come from the pool's size or from E?

``odds POLICY [FIELD=VALUE ...]``: trains Idle at batch 1024 for 12000 updates and every 1000 prints E's resampled
MMD (two draws), the mean and 99th percentile of E's odds over random pairs of ``D`` (the true ratio averages 1),
the mean bootstrapped odds ``w_c`` over the last 1000 updates, and the resampling's effective sample size
``1 / sum(p^2)`` over the pool, the median over the start states (the pool's size when every odds is equal, 1 when
one pair takes all).

``dims POLICY UPDATES [mask-sparse] [FIELD=VALUE ...]``: trains Idle (the session-9 setting: batch 1024, pairs
resampled by E's odds) for one policy at g 0.9 and every 500 updates prints E's resampled MMD to the truth on all
features, on the dense ones and on the sparse ones (state dimensions that are zero on over 90% of ``D``'s rows,
Ant's contact forces), each over the data marginal's on the same features, and the effective sample size.
``mask-sparse`` zeroes the sparse dimensions of E's and G's inputs: does E drift by reading them?

``marginal POLICY``: the spread of the measurement itself: MMD² to the g 0.9 truth of 20 single draws of 200
pairs from the data marginal, and the means of consecutive pairs of them (as ``dims`` takes two draws) over their
overall mean.

``nearest POLICY [STATE_DIMS] [SEED]``: how near a pool of ``D``'s pairs lets a resampling come: at g 0.9 and 0.99,
each real future replaced by its nearest pair in a uniform pool of 1024 to 100k pairs, over the data marginal, on
the features of the first ``STATE_DIMS`` state dimensions (default all) and the action.

``mc UPDATES [FIELD=VALUE ...]``: E trained by plain classification on the behaviour's own g 0.9 futures in ``D``
(Monte Carlo, no bootstrapping), its resampling measured against the same futures: separates E's network from
C-learning's bootstrapping.

``floor POLICY [G1] [SEED]``: how close a sampler of ``D``'s pairs can come to the g 0.99 truth, with no error of
E's at all (the start states, truth and data marginal of the experiment's ``--seed SEED``, default 0, so every
figure is over the CSV's ``marginal_mmd``). It prints the share of the
truth's pairs at terminal states, the nearest pairs of ``D`` over the data marginal (the experiment's
``nearest_data_mmd``), the same with ``D``'s terminal next states (each with the policy's action) among the
candidates, and three compositions of a perfect ``G1`` step (default 0.9, as ``compose_from``), each step a real
future of ``G1``: exact (a check on the composition), snapped to its nearest pair of ``D`` and stopped where the
real step terminated, snapped and going on (a resampling of ``D``'s pairs never meets a terminal state), and
snapped to its nearest among ``D``'s pairs and terminal states and stopped where that is a terminal state (the
floor of a resampling whose pools hold ``D``'s terminal states).

``average POLICY UPDATES [FIELD=VALUE ...]``: trains Idle (the session-8 setting plus the fields given) for one
policy, and every 750 updates measures E's resampled MMD² to the g 0.9 and g 0.99 truths, each over the data
marginal's, four times from the same training: with E itself, with its target copy (``target_tau``) and with two
slower Polyak averages of E (factors 0.001 and 0.0003) that the probe keeps. Would resampling with averaged
weights hold the dip that the experiment's curves reach after 1500-3000 updates and then lose?

``spread POLICY UPDATES [FIELD=VALUE ...]``: trains Idle (the session-8 setting plus the fields given) for one
policy exactly as the experiment's seed does (one learner serving g 0.99 and 0.9, built for 0.99), and at each of
the last five measurement points (every 750 updates from ``UPDATES - 3000``) measures the generated and the
E-resampled pairs' MMD² to each truth four times, each over the data marginal's. Per case it prints the variance
of one draw within a point (the measurement's: the resampling's and the policy's draws, E and G held) and the
variance of the point means less the within variance over four (E's and G's own swings between points): do the
experiment's swings come from the measurement or from the learner?

``ensemble POLICY UPDATES [FIELD=VALUE ...]``: trains three Idle learners apart for one policy (the experiment's
seed-0 learner, as ``spread`` does, and two with other training seeds, on the same start states, truths and
pool), and at each of the last five points measures each one's E-resampled pairs once and the resampling by the
mean of their three logits twice, each over the data marginal's MMD²: is the level where E settles limited by
the part of its error that changes with the training's draws?

All run on hopper-mixed unless ``TASK`` (an environment's mixed task) is set in the environment, and at the
idle-mmd experiment's seed 0 (start states, truths, Idle's draws) unless ``SEED`` is. Run from the
repository root: ``.venv/bin/python scripts/idle_probes.py pool step-0120000 15000``, or ``TASK=halfcheetah-mixed
.venv/bin/python scripts/idle_probes.py pool step-0270000 7500 batch_size=1024``.
"""

import copy
import os
import sys
import time
from contextlib import contextmanager
from functools import partial

import numpy as np
import torch

from baselines.experiments.idle_mmd import (
    NEAREST_POOL,
    ExperimentPlan,
    IdleRun,
    data_marginal_pairs,
    idle_policies,
    in_kernel_units,
    measure_truth,
    mmd_squared,
    nearest_candidates,
    nearest_pairs,
    real_futures,
    sample_action,
    shared_inputs,
)
from baselines.idle import IdleConfig, idle_batch, make_idle
from baselines.termination import termination_fn
from offirl_bench.config import parse_overrides
from offirl_bench.data import load_offline_data
from offirl_bench.nn import descend, load_actor, polyak_update
from offirl_bench.tasks import dataset_env, get_task

SETTING = {
    "generator_loss": "weighted_mle",
    "condition": "state_action",
    "clip_scale": 10,
    "lr": 3e-4,
    "target_tau": 0.005,
}


def probe_task():
    """The mixed task the probes run on: ``TASK`` from the environment, hopper-mixed by default."""
    return get_task(os.environ.get("TASK", "hopper-mixed"))


def probe_actor(task, policy_name: str):
    """The committed Idle snapshot ``policy_name`` of ``task``'s environment."""
    policy = next(p for p in idle_policies(dataset_env(task.expert_dataset)) if p["name"] == policy_name)
    return load_actor(policy["path"])[0]


def setup(policy_name: str, overrides: dict, discounts: tuple[float, ...] = (0.9,)):
    """The experiment's data, kernel scale and the truth of the first of ``discounts`` for one policy of
    ``TASK``'s environment (the kernel on the state dimensions Idle reads, as in the experiment), and an untrained
    IdleRun learning that discount; with more discounts, the truths of all of them in ``run.truths``."""
    task, seed = probe_task(), int(os.environ.get("SEED", "0"))
    inputs = ExperimentPlan(task.id, list(discounts), [], 0, 0, 200, seed, overrides).inputs()
    data, real, scale, start_index = inputs.data, inputs.real, inputs.scale, inputs.start_index
    actor = probe_actor(task, policy_name)
    truths = {d: measure_truth(task, data, actor, start_index, d, scale, seed) for d in discounts}
    truth = truths[discounts[0]]
    config = IdleConfig(**{**SETTING, **overrides})
    starts = torch.as_tensor(data.obs[start_index])
    terminated = termination_fn(task.env_id)
    run = IdleRun(real, actor, discounts[0], config, starts, inputs.pool, scale, seed, terminated, inputs.expert_rows)
    run.truths = truths
    print(f"marginal {truth.marginal_mmd:.4f} reference {truth.reference_mmd:.4f} {config}", flush=True)
    return data, scale, truth, run


def pool_probe(policy_name: str, updates: int, fields: list[str]) -> None:
    """E's resampled MMD against the pool's size, after ``updates`` updates."""
    data, scale, truth, run = setup(policy_name, parse_overrides(IdleConfig, fields))
    for _ in range(updates):
        run.update()
    draws = [
        mmd_squared(in_kernel_units(data_marginal_pairs(data, 200, np.random.default_rng(100 + k)), scale), truth.pairs)
        for k in range(5)
    ]
    print("marginal draws", " ".join(f"{m:.4f}" for m in draws), flush=True)
    policy = partial(run.policy_sample, generator=run.measuring)
    for size in (1024, 4096, 16384, 65536):
        started, values = time.time(), []
        for k in range(4):
            pool = pool_of(run, data, size, 10 + k)
            resampled = run.idle.resampled(run.starts, pool, policy, run.measuring)
            values.append(mmd_squared(run.features(resampled), truth.pairs))
        print(
            f"{size} resampled {np.mean(values):.4f} +- {np.std(values):.4f}",
            " ".join(f"{v:.4f}" for v in values),
            f"{time.time() - started:.0f}s",
            flush=True,
        )


def pool_of(run, data, size: int, seed: int) -> torch.Tensor:
    """``size`` pairs of ``D`` from the marginal E's odds are over: uniform draws, or Idle's own pool where its
    pools are not uniform (a share of ``D_E``, or ``D``'s terminal states)."""
    if run.idle.pools_are_uniform:
        return torch.as_tensor(data_marginal_pairs(data, size, np.random.default_rng(seed)), dtype=torch.float32)
    return run.idle.data_pool(size, torch.Generator().manual_seed(seed))


def odds_probe(policy_name: str, fields: list[str]) -> None:
    """E's resampled MMD and the scale of its odds every 1000 updates at batch 1024."""
    _, _, truth, run = setup(policy_name, {"batch_size": 1024, **parse_overrides(IdleConfig, fields)})
    policy = partial(run.policy_sample, generator=run.measuring)
    probe = idle_batch(run.real, 4096, torch.Generator().manual_seed(5))
    w_c = []
    for step in range(12001):
        if step % 1000 == 0:
            mmd = np.mean(
                [
                    mmd_squared(
                        run.features(run.idle.resampled(run.starts, run.pool, policy, run.measuring)), truth.pairs
                    )
                    for _ in range(2)
                ]
            )
            with torch.no_grad():
                a_t1 = run.actor.sample(probe["s_t1"], torch.Generator().manual_seed(6))[0]
                odds = run.idle.log_ratio(probe["s_t1"], probe["s_plus"], probe["a_plus"], a_t1).exp()
            print(
                step,
                f"resampled {mmd:.4f} odds mean {odds.clamp(max=run.idle.max_weight).mean():.2f}",
                f"p99 {odds.quantile(0.99):.1f} w_c {np.mean(w_c) if w_c else 0:.2f}",
                f"ess {effective_sample_size(run, policy):.0f} of {len(run.pool)}",
                flush=True,
            )
            w_c = []
        out = run.update()
        if "w_c" in out:  # C-learning's bootstrapped odds; td_infonce has none
            w_c.append(out["w_c"].item())


def dims_probe(policy_name: str, updates: int, rest: list[str]) -> None:
    """E's resampled MMD on all, dense and sparse features every 500 updates."""
    mask = "mask-sparse" in rest
    fields = [f for f in rest if f != "mask-sparse"]
    overrides = {"batch_size": 1024, "compose_from": 0.9, "sample_by": "resampling"}
    data, scale, truth, run = setup(policy_name, {**overrides, **parse_overrides(IdleConfig, fields)})
    sparse = np.flatnonzero((np.abs(data.obs) < 1e-8).mean(0) > 0.9)
    dense = np.setdiff1d(np.arange(truth.pairs.shape[1]), sparse)
    if mask:
        mask_sparse_inputs(run.idle, sparse)

    def mmds(pairs: np.ndarray) -> np.ndarray:
        """MMD² on all, dense and sparse features (NaN where an environment has no sparse ones)."""
        parts = (slice(None), dense, sparse)
        return np.array([mmd_squared(pairs[:, c], truth.pairs[:, c]) if pairs[:, c].size else np.nan for c in parts])

    draws = [in_kernel_units(data_marginal_pairs(data, 200, np.random.default_rng(100 + k)), scale) for k in range(5)]
    marginal = np.mean([mmds(pairs) for pairs in draws], 0)
    print(f"{len(sparse)} sparse dimensions; marginal all / dense / sparse", np.round(marginal, 4), flush=True)
    policy = partial(run.policy_sample, generator=run.measuring)
    for step in range(updates + 1):
        if step % 500 == 0:
            draws = [run.features(run.idle.resampled(run.starts, run.pool, policy, run.measuring)) for _ in range(2)]
            resampled = np.mean([mmds(pairs) for pairs in draws], 0)
            ratios = " ".join(f"{r:.2f}" for r in resampled / marginal)
            print(
                step,
                "resampled / marginal, all dense sparse:",
                ratios,
                f"ess {effective_sample_size(run, policy):.0f}",
                flush=True,
            )
        if step < updates:
            run.update()


def mask_sparse_inputs(idle, sparse: np.ndarray) -> None:
    """Zero the ``sparse`` state dimensions wherever a state is among E's or G's standardised inputs: an infinite
    scale standardises them to 0. G's raw samples are then undefined there, so only an Idle that samples by
    resampling may be masked."""
    assert idle.config.sample_by == "resampling", "a masked Idle's generator cannot sample"
    idle.obs_std[torch.as_tensor(sparse)] = float("inf")


def marginal_probe(policy_name: str) -> None:
    """MMD² of 20 single data-marginal draws to one truth, and the means of two over the overall mean."""
    data, scale, truth, _ = setup(policy_name, {"sample_by": "resampling"})
    draws = np.array(
        [
            mmd_squared(
                in_kernel_units(data_marginal_pairs(data, 200, np.random.default_rng(1000 + k)), scale), truth.pairs
            )
            for k in range(20)
        ]
    )
    print("single draws", np.round(draws, 4))
    print(f"mean {draws.mean():.4f} sd {draws.std():.4f} min {draws.min():.4f} max {draws.max():.4f}")
    print("means of two draws over the mean:", np.round(draws.reshape(10, 2).mean(1) / draws.mean(), 2), flush=True)


def floor_probe(policy_name: str, g1: float, seed: int) -> None:
    """The g 0.99 truth's terminal share, and over the data marginal its nearest pairs of ``D`` (with and without
    ``D``'s terminal states) and the compositions of a perfect ``g1`` step: exact, snapped and stopped, snapped,
    snapped with the terminal states and stopped at them."""
    task = probe_task()
    data = load_offline_data(task).all()
    _, scale, start_index, _ = shared_inputs(data, 200, seed)
    actor = probe_actor(task, policy_name)
    truth = measure_truth(task, data, actor, start_index, 0.99, scale, seed)
    marginal = truth.marginal_mmd
    candidates = nearest_candidates(data, scale, seed)
    with_terminal = np.concatenate([candidates, in_kernel_units(terminal_pairs(data, actor, seed), scale)])
    with_terminal_mmd = mmd_squared(nearest_pairs(with_terminal, truth.pairs), truth.pairs)
    head = f"{policy_name} g 0.99, seed {seed}: truth at terminal states {truth.terminal_share:.2f}"
    print(f"{head}, marginal {marginal:.4f}")
    print(f"  nearest pairs of D: {truth.nearest_data_mmd / marginal:.2f}x")
    print(f"  and D's terminal states: {with_terminal_mmd / marginal:.2f}x")
    snap = lambda pairs: nearest_pairs(candidates, pairs / scale) * scale  # noqa: E731
    snap_t = lambda pairs: nearest_pairs(with_terminal, pairs / scale) * scale  # noqa: E731
    compositions = (
        ("exact", None, "real"),
        ("snapped, stopped", snap, "real"),
        ("snapped, going on", snap, None),
        ("snapped with D's terminal states, stopped at them", snap_t, "snapped"),
    )
    for label, snapped, stop in compositions:
        composed = in_kernel_units(
            composed_futures(task.env_id, actor, data.obs[start_index], g1, seed, snapped, stop), scale
        )
        print(f"  composed from g {g1}, {label}: {mmd_squared(composed, truth.pairs) / marginal:.2f}x", flush=True)


def nearest_probe(policy_name: str, state_dims: int, seed: int) -> None:
    """At g 0.9 and 0.99, over the data marginal: each real future replaced by its nearest pair among uniform pools
    of ``D`` of 1024 to 100k pairs (one pool shared by all start states, as a resampling's is; three pools each),
    on the kernel's features of ``state_dims`` (0: all)."""
    task = probe_task()
    data = load_offline_data(task).all()
    _, scale, start_index, _ = shared_inputs(data, 200, seed, state_dims)
    actor = probe_actor(task, policy_name)
    for discount in (0.9, 0.99):
        truth = measure_truth(task, data, actor, start_index, discount, scale, seed)
        ratios = {
            size: [
                mmd_squared(nearest_pairs(pool, truth.pairs), truth.pairs) / truth.marginal_mmd
                for pool in (
                    in_kernel_units(data_marginal_pairs(data, size, np.random.default_rng(seed + 20 + k)), scale)
                    for k in range(3)
                )
            ]
            for size in (1024, 4096, 16384, 100_000)
        }
        cells = "  ".join(f"{size}: {np.mean(r):.2f}x ({min(r):.2f}-{max(r):.2f})" for size, r in ratios.items())
        print(f"{policy_name} g {discount}, marginal {truth.marginal_mmd:.4f}; nearest in pools of {cells}", flush=True)


def mc_probe(updates: int, fields: list[str]) -> None:
    """E trained by plain classification on the behaviour's own futures in ``D`` (Monte Carlo, no bootstrapping:
    a pair ``k ~ Geometric(1 - g)`` rows on in the same episode, the episode's last row past its end, against a
    random pair of ``D``), then every 1000 updates, for each of 20 start rows (with their own actions), the MMD of
    100 pairs resampled by E's odds to 100 of that row's futures along its episode, over 100 marginal pairs': can
    E's network learn a conditional occupancy on these features at all, with no bootstrapping? (Per start row,
    since the futures of many random rows of ``D`` pooled together are ``D``'s marginal itself.) The pool is the
    experiment's 4096 pairs, or ``resample_pool`` uniform pairs of ``D`` where that is set. It prints first
    the same for each future replaced by its nearest pair in the resampling's pool: how near the pool lets it
    come."""
    task = probe_task()
    data = load_offline_data(task).all()
    overrides = parse_overrides(IdleConfig, fields)
    real, scale, start_index, pool = shared_inputs(data, 20, 0, overrides.get("state_dims", 0))
    config = IdleConfig(**{**SETTING, "batch_size": 1024, **overrides})
    generator, measuring = torch.Generator().manual_seed(0), torch.Generator().manual_seed(1)
    idle = make_idle(real, 0.9, config, generator, None)
    last, rng = episode_last_rows(data), np.random.default_rng(7)
    if config.resample_pool != len(pool):
        pool = torch.as_tensor(
            data_marginal_pairs(data, config.resample_pool, np.random.default_rng(8)), dtype=torch.float32
        )

    def futures(rows: np.ndarray) -> np.ndarray:
        ahead = np.minimum(rows + rng.geometric(1 - 0.9, size=len(rows)), last[rows])
        return np.concatenate([data.obs[ahead], data.action[ahead]], 1)

    def per_start_mmd(sampler) -> float:
        return np.mean(
            [
                mmd_squared(in_kernel_units(sampler(row), scale), in_kernel_units(futures(np.full(100, row)), scale))
                for row in start_index
            ]
        )

    def resampled(row: int) -> np.ndarray:
        s, a = torch.as_tensor(data.obs[[row] * 100]), torch.as_tensor(data.action[[row] * 100])
        return torch.cat(idle.resampled(s, pool, lambda _: a, measuring), -1).numpy()

    marginal = per_start_mmd(lambda _: data_marginal_pairs(data, 100, rng))
    pool_units = in_kernel_units(pool.numpy(), scale)
    nearest = np.mean(
        [
            mmd_squared(nearest_pairs(pool_units, truth), truth)
            for truth in (in_kernel_units(futures(np.full(100, row)), scale) for row in start_index)
        ]
    )
    print(f"marginal {marginal:.4f}, nearest in the pool {nearest / marginal:.2f}x {config}", flush=True)
    for step in range(updates + 1):
        if step % 1000 == 0:
            mmd = per_start_mmd(resampled)
            print(f"{step} resampled {mmd:.4f} ({mmd / marginal:.2f}x the marginal)", flush=True)
        rows = rng.integers(len(data.obs), size=config.batch_size)
        pairs = torch.as_tensor(
            np.concatenate([futures(rows), data_marginal_pairs(data, len(rows), rng)]), dtype=torch.float32
        )
        s, a = torch.as_tensor(data.obs[rows]).repeat(2, 1), torch.as_tensor(data.action[rows]).repeat(2, 1)
        logits = idle.log_ratio(s, *pairs.split([idle.obs_dim, idle.act_dim], -1), a)
        labels = torch.cat([torch.ones(len(rows)), torch.zeros(len(rows))])
        descend(idle.e_opt, torch.nn.functional.binary_cross_entropy_with_logits(logits, labels))


def episode_last_rows(data) -> np.ndarray:
    """For each row of ``D``, the index of its episode's last row (an episode's rows are consecutive, their
    timesteps counting up by one)."""
    n = len(data.obs)
    starts = np.ones(n, bool)
    starts[1:] = (data.episode_id[1:] != data.episode_id[:-1]) | (data.timestep[1:] != data.timestep[:-1] + 1)
    start_rows = np.flatnonzero(starts)
    ends = np.append(start_rows[1:], n) - 1
    return ends[np.searchsorted(start_rows, np.arange(n), side="right") - 1]


def terminal_pairs(data, actor, seed: int) -> np.ndarray:
    """``D``'s terminal next states, as many as their share of ``D`` among :data:`NEAREST_POOL` rows, each with an
    action of the policy."""
    states = data.next_obs[data.terminated.astype(bool)]
    rows = np.random.default_rng(seed + 5).integers(len(states), size=round(NEAREST_POOL * data.terminated.mean()))
    return np.stack([np.concatenate([s, sample_action(actor, s)]) for s in states[rows]])


def composed_futures(
    env_id: str, actor, starts: np.ndarray, g1: float, seed: int, snap, stop: str | None
) -> np.ndarray:
    """One g 0.99 future pair per start state, composed of real ``g1`` futures (:func:`real_futures`), each from
    the last one's state and, with ``snap``, replaced by what it returns. A chain stops where the real step ended
    at a terminal state (``stop="real"``), where the pair it keeps is one (``"snapped"``), or never (None)."""
    going_on = (0.99 - g1) / (1 - g1)
    terminal = termination_fn(env_id)
    pairs, states = np.zeros((len(starts), starts.shape[1] + actor.act_dim)), starts.copy()
    rows, rng, step = np.arange(len(starts)), np.random.default_rng(seed + 11), 0
    while len(rows):
        future, ended = real_futures(env_id, actor, states[rows], g1, seed * 1000 + step)
        pairs[rows] = future if snap is None else snap(future)
        states[rows] = pairs[rows, : starts.shape[1]]
        if stop == "snapped":
            ended = terminal(torch.as_tensor(states[rows])).numpy()
        keep = rng.random(len(rows)) < going_on
        rows, step = rows[keep & ~ended] if stop else rows[keep], step + 1
    return pairs


def average_probe(policy_name: str, updates: int, fields: list[str]) -> None:
    """E's resampled MMD over the data marginal's at g 0.9 and 0.99, from E, its target copy and two slow averages."""
    _, _, _, run = setup(policy_name, parse_overrides(IdleConfig, fields), discounts=(0.9, 0.99))
    idle = run.idle
    averages = {factor: copy.deepcopy(idle.evaluator).requires_grad_(False) for factor in (0.001, 0.0003)}
    evaluators = {"E": idle.evaluator, "target": idle._evaluator(target=True)}
    evaluators |= {f"average{factor:g}": net for factor, net in averages.items()}
    policy = partial(run.policy_sample, generator=run.measuring)
    print("updates", *(f"{name}@{d:g}" for name in evaluators for d in run.truths), flush=True)
    for step in range(updates + 1):
        if step % 750 == 0:
            ratios = [
                resampled_over_marginal(run, net, truth, d, policy)
                for net in evaluators.values()
                for d, truth in run.truths.items()
            ]
            print(step, *(f"{r:.3f}" for r in ratios), flush=True)
        if step < updates:
            run.update()
            for factor, net in averages.items():
                polyak_update(net, idle.evaluator, factor)


def resampled_over_marginal(run, net, truth, discount: float, policy) -> float:
    """MMD² of the pairs resampled by ``net`` in E's place, to ``truth``, over the data marginal's."""
    with evaluator_swapped(run.idle, net):
        pairs = run.idle.resampled(run.starts, run.pool, policy, run.measuring, discount)
    return mmd_squared(run.features(pairs), truth.pairs) / truth.marginal_mmd


@contextmanager
def evaluator_swapped(idle, net):
    """``idle`` with ``net`` in E's place for the duration."""
    online, idle.evaluator = idle.evaluator, net
    try:
        yield
    finally:
        idle.evaluator = online


ENSEMBLE = 3


def ensemble_probe(policy_name: str, updates: int, fields: list[str]) -> None:
    """Each of three Idle learners' resampled MMD over the data marginal's, and their logits' mean's."""
    seed = int(os.environ.get("SEED", "0"))
    _, _, _, run = setup(policy_name, parse_overrides(IdleConfig, fields), discounts=(0.99, 0.9))
    members = [run] + [member_of(run, seed + 1000 * k) for k in range(1, ENSEMBLE)]
    nets = [member.idle.evaluator for member in members]
    policy = partial(run.policy_sample, generator=run.measuring)
    values = {}  # (discount, "members" or "ensemble") -> ratios
    for step in range(updates + 1):
        if step >= updates - 3000 and step % 750 == 0:
            for d, truth in run.truths.items():
                alone = [resampled_over_marginal(run, net, truth, d, policy) for net in nets]
                together = [ensemble_over_marginal(run, nets, truth, d, policy) for _ in range(2)]
                values.setdefault((d, "members"), []).extend(alone)
                values.setdefault((d, "ensemble"), []).extend(together)
                print(
                    step,
                    f"g{d:g}",
                    "members",
                    *(f"{r:.3f}" for r in alone),
                    "ensemble",
                    *(f"{r:.3f}" for r in together),
                    flush=True,
                )
        if step < updates:
            for member in members:
                member.update()
    for d in run.truths:
        members_mean, ensemble_mean = np.mean(values[(d, "members")]), np.mean(values[(d, "ensemble")])
        print(
            f"g{d:g}: members {members_mean:.3f} ensemble {ensemble_mean:.3f} ratio {ensemble_mean / members_mean:.2f}"
        )


def member_of(run, seed: int) -> IdleRun:
    """An Idle learner like ``run``'s (built for the largest discount it serves, as the experiment builds one), its
    weights and training draws from ``seed``, on ``run``'s start states and pool."""
    idle = run.idle
    member = IdleRun(
        run.real,
        run.actor,
        max(run.truths),
        run.config,
        run.starts,
        run.pool,
        run.scale,
        seed,
        idle.terminated,
        idle.expert_rows,
    )
    member.pool = run.pool
    return member


def ensemble_over_marginal(run, nets, truth, discount: float, policy) -> float:
    """MMD² of the pairs resampled by the mean of ``nets``' logits, to ``truth``, over the data marginal's."""
    idle = run.idle

    def averaged_probabilities(s, a, pool):
        s_plus, a_plus = pool.split([idle.obs_dim, idle.act_dim], -1)
        future, logits = idle._future(s_plus, a_plus), []
        for net in nets:
            with evaluator_swapped(idle, net):
                logits.append(idle._logits_over(s, a, future, pairs_per_pass=idle.hidden_pass_pairs))
        return torch.softmax(torch.stack(logits).mean(0), 1)

    idle.resampling_probabilities = averaged_probabilities
    try:
        return resampled_over_marginal(run, idle.evaluator, truth, discount, policy)
    finally:
        del idle.resampling_probabilities


@torch.no_grad()
def effective_sample_size(run, policy) -> float:
    """The median over the start states of ``1 / sum(p^2)``, ``p`` the resampling's probabilities over the pool."""
    p = run.idle.resampling_probabilities(run.starts, policy(run.starts), run.pool)
    return (1 / p.pow(2).sum(1)).median().item()


SPREAD_DRAWS = 4


def spread_probe(policy_name: str, updates: int, fields: list[str]) -> None:
    """Within-point (measurement) against between-point (learner) spread of the last five points' ratios."""
    _, _, _, run = setup(policy_name, parse_overrides(IdleConfig, fields), discounts=(0.99, 0.9))
    values = {}  # (kind, discount) -> one list of draws per point
    for step in range(updates + 1):
        if step >= updates - 3000 and step % 750 == 0:
            for d, truth in run.truths.items():
                draws = [run.measure(truth.pairs, d) for _ in range(SPREAD_DRAWS)]
                for kind in ("mmd", "resampled_mmd"):
                    ratios = [draw[kind] / truth.marginal_mmd for draw in draws]
                    values.setdefault((kind, d), []).append(ratios)
                    print(step, f"g{d:g}", kind, *(f"{r:.3f}" for r in ratios), flush=True)
        if step < updates:
            run.update()
    for (kind, d), points in sorted(values.items()):
        within, between, mean = spread_of(np.array(points))
        print(f"{kind} g{d:g}: mean {mean:.3f} within-point sd {within**0.5:.3f} between-point sd {between**0.5:.3f}")


def spread_of(points: np.ndarray) -> tuple[float, float, float]:
    """For draws ``points[point, draw]``: the pooled variance of one draw within a point, the variance of the
    point means less its share of that (floored at 0), and the overall mean."""
    within = points.var(axis=1, ddof=1).mean()
    between = max(points.mean(axis=1).var(ddof=1) - within / points.shape[1], 0.0)
    return float(within), float(between), float(points.mean())


if __name__ == "__main__":
    torch.set_num_threads(1)
    command, name, *rest = sys.argv[1:]
    if command == "pool":
        pool_probe(name, int(rest[0]), rest[1:])
    elif command == "dims":
        dims_probe(name, int(rest[0]), rest[1:])
    elif command == "marginal":
        marginal_probe(name)
    elif command == "mc":
        mc_probe(int(name), rest)
    elif command == "nearest":
        nearest_probe(name, int(rest[0]) if rest else 0, int(rest[1]) if len(rest) > 1 else 0)
    elif command == "average":
        average_probe(name, int(rest[0]), rest[1:])
    elif command == "ensemble":
        ensemble_probe(name, int(rest[0]), rest[1:])
    elif command == "spread":
        spread_probe(name, int(rest[0]), rest[1:])
    elif command == "floor":
        floor_probe(name, float(rest[0]) if rest else 0.9, int(rest[1]) if len(rest) > 1 else 0)
    else:
        odds_probe(name, rest)
