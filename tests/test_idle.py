"""Idle on a linear-Gaussian system whose discounted occupancy is known in closed form.

Data: ``s ~ N(0, 1)``, ``a = K s + N(0, sa^2)``, ``s' = A s + B a + N(0, se^2)``; the policy
is the behaviour policy. From ``s`` the state ``k`` steps on is ``N(c^k s, v_k)``
with ``c = A + B K`` and ``v_k = q (1 - c^{2k}) / (1 - c^2)``, ``q = B^2 sa^2 + se^2``, so
``rho(s+ | s) = (1 - g) sum_k g^(k-1) N(s+; c^k s, v_k)`` and the occupancy's mean is
``(1 - g) c s / (1 - g c)``. The action part of ``rho / P_D`` cancels.
"""

import numpy as np
import pytest
import torch

from baselines.common import row_indices
from baselines.idle import IdleConfig, make_idle
from offirl_bench.errors import UserError

A, B, K, SA, SE = 0.8, 0.5, -0.4, 0.3, 0.3
C = A + B * K
Q = B**2 * SA**2 + SE**2
KB, SB = 0.3, 0.6
"""An off-policy behaviour: its first step moves the state by ``A + B KB = 0.95`` times, the target's by ``C = 0.6``."""
POOL = 1024
"""Pairs of ``D`` per resampling draw in these tests: enough for one dimension, a quarter of the default's 4096."""


def as_tensor(x):
    return torch.as_tensor(x, dtype=torch.float32)


def linear_gaussian_data(n: int, rng) -> dict[str, torch.Tensor]:
    s = rng.normal(size=(n, 1))
    a = K * s + SA * rng.normal(size=(n, 1))
    s_next = A * s + B * a + SE * rng.normal(size=(n, 1))
    return {"obs": as_tensor(s), "action": as_tensor(a), "next_obs": as_tensor(s_next), "done": torch.zeros(n)}


def true_log_ratio(s: np.ndarray, s_plus: np.ndarray, g: float, terms: int = 60) -> np.ndarray:
    density = np.zeros_like(s)
    for k in range(1, terms + 1):
        var = Q * (1 - C ** (2 * k)) / (1 - C**2)
        density += (1 - g) * g ** (k - 1) * np.exp(-((s_plus - C**k * s) ** 2) / (2 * var)) / np.sqrt(2 * np.pi * var)
    marginal = np.exp(-(s_plus**2) / 2) / np.sqrt(2 * np.pi)
    return np.log(density) - np.log(marginal)


def behaviour_policy(generator):
    return lambda s: K * s + SA * torch.randn(s.shape, generator=generator)


def true_occupancy_samples(s0: float, n: int, rng, g: float) -> np.ndarray:
    k = rng.geometric(1 - g, size=n)
    return C**k * s0 + np.sqrt(Q * (1 - C ** (2 * k)) / (1 - C**2)) * rng.normal(size=n)


def off_policy_data(n: int, rng) -> dict[str, torch.Tensor]:
    """Like :func:`linear_gaussian_data`, but the data's actions come from another policy, ``a = KB s + N(0, SB^2)``."""
    s = rng.normal(size=(n, 1))
    a = KB * s + SB * rng.normal(size=(n, 1))
    s_next = A * s + B * a + SE * rng.normal(size=(n, 1))
    return {"obs": as_tensor(s), "action": as_tensor(a), "next_obs": as_tensor(s_next), "done": torch.zeros(n)}


def trained_idle(
    g: float,
    generator_loss: str,
    updates: int = 4000,
    data=None,
    condition: str = "state",
    expert_rows: int = 0,
    terminated=None,
    **fields,
):
    data = linear_gaussian_data(20_000, np.random.default_rng(0)) if data is None else data
    config = IdleConfig(lr=1e-3, hidden=64, layers=2, generator_loss=generator_loss, condition=condition, **fields)
    generator = torch.Generator().manual_seed(0)
    idle = make_idle(data, g, config, generator, terminated, expert_rows)
    policy = behaviour_policy(generator)
    for _ in range(updates):
        idle.update(idle.batch(data, generator), policy, generator)
    return idle, generator


def ratio_correlation(idle, g: float, rng) -> float:
    s, s_plus = rng.normal(size=(4000, 1)), rng.normal(size=(4000, 1))
    with torch.no_grad():
        predicted = idle.log_ratio(as_tensor(s), as_tensor(s_plus), as_tensor(K * s_plus)).numpy()
    return np.corrcoef(predicted, true_log_ratio(s, s_plus, g).reshape(-1))[0, 1]


def assert_generates_the_occupancy(idle, generator, g: float, starts: tuple[float, ...], policy=None) -> None:
    """G's samples from each start state have the closed-form occupancy's mean (within 0.15) and spread (25%)."""
    rng = np.random.default_rng(2)
    for s0 in starts:
        generated, _ = idle.generate(torch.full((3000, 1), s0), generator, policy=policy)
        truth = true_occupancy_samples(s0, 3000, rng, g)
        assert generated.mean().item() == pytest.approx(truth.mean(), abs=0.15)
        assert generated.std().item() == pytest.approx(truth.std(), rel=0.25)


def test_evaluation_odds_track_the_occupancy_ratio_under_the_adversarial_generator():
    idle, _ = trained_idle(0.8, "adversarial")
    assert ratio_correlation(idle, 0.8, np.random.default_rng(1)) > 0.8, "E/(1-E) must track rho/P_D"


def test_weighted_mle_generator_and_its_odds_match_the_occupancy():
    g = 0.5
    idle, generator = trained_idle(g, "weighted_mle")
    assert ratio_correlation(idle, g, np.random.default_rng(1)) > 0.8, "E/(1-E) must track rho/P_D"
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 0.0, 1.5))


def test_state_action_conditioning_learns_the_target_policys_occupancy_from_off_policy_data():
    """The paper's ``E(s+ | s)`` with odds clipped at ``1 / (1 - g)`` gives means of -1.06 and 1.18 here (truth
    -0.62 and 0.64): the data's first action is not the policy's, and the action part of the ratio exceeds 2."""
    g = 0.5
    data = off_policy_data(20_000, np.random.default_rng(0))
    idle, generator = trained_idle(g, "weighted_mle", data=data, condition="state_action", clip_scale=10.0)
    rng = np.random.default_rng(2)
    for s0 in (-1.5, 1.5):
        generated, _ = idle.generate(torch.full((3000, 1), s0), generator)
        truth = true_occupancy_samples(s0, 3000, rng, g)
        assert generated.mean().item() == pytest.approx(truth.mean(), abs=0.15)


def test_nearest_pairs_finds_each_targets_closest_candidate():
    from baselines.experiments.idle_mmd import nearest_pairs

    rng = np.random.default_rng(0)
    candidates, targets = rng.normal(size=(5000, 3)), rng.normal(size=(40, 3))
    brute = candidates[((targets[:, None] - candidates[None]) ** 2).sum(-1).argmin(1)]
    assert np.array_equal(nearest_pairs(candidates, targets, chunk=777), brute)


def test_real_futures_flag_the_pairs_at_terminal_states():
    """A future flagged as ended is at a state Hopper's termination rule ends, and no other one is."""
    from baselines.experiments.idle_mmd import real_future_pairs, real_futures
    from baselines.termination import hopper_terminated
    from offirl_bench.envs import make_env
    from offirl_bench.nn import SquashedGaussianActor

    env = make_env("Hopper-v5")
    starts = np.stack([env.reset(seed=k)[0] for k in range(12)])
    env.close()
    torch.manual_seed(0)
    actor = SquashedGaussianActor(starts.shape[1], 3, 8, 1)
    pairs, ended = real_futures("Hopper-v5", actor, starts, 0.99, seed=0)
    assert 0 < ended.sum() < len(ended)
    assert np.array_equal(ended, hopper_terminated(torch.as_tensor(pairs[:, : starts.shape[1]])).numpy())
    assert np.array_equal(real_future_pairs("Hopper-v5", actor, starts, 0.99, seed=0), pairs)


def test_mmd_is_near_zero_for_one_distribution_and_grows_with_a_shift():
    from baselines.experiments.idle_mmd import mmd_squared

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    assert abs(mmd_squared(x, y)) < 0.01
    assert mmd_squared(x, y + 1.0) > 0.1 > mmd_squared(x, y + 0.2)


def test_idle_mmd_command_writes_its_csv_and_figure(tiny_suite, tmp_path):
    import csv

    from offirl_bench.cli import main

    assert (
        main(
            [
                "idle-mmd",
                "--task",
                "hopper-mixed",
                "--discount",
                "0.9",
                "--updates",
                "20",
                "--eval-every",
                "10",
                "--starts",
                "15",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    with (tmp_path / "hopper-mixed.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {"policy", "policy_return", "discount", "updates", "mmd", "reference_mmd"} <= set(rows[0])
    for baseline in ("resampled_mmd", "marginal_mmd", "successor_mmd", "nearest_data_mmd"):
        assert all(np.isfinite(float(r[baseline])) for r in rows), baseline
    assert len(rows) == 2 * 2 * 3  # policies x generator losses x evaluations
    assert (tmp_path / "hopper-mixed.png").stat().st_size > 1000
    (tmp_path / "hopper-mixed.png").unlink()
    assert main(["idle-mmd", "--task", "hopper-mixed", "--redraw", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "hopper-mixed.png").stat().st_size > 1000


def test_idle_mmd_workers_give_the_rows_of_one_process(tiny_suite, tmp_path):
    """``--workers 2`` trains the two policies in two processes at once; at one thread each, the CSV is the one
    process's, byte for byte."""
    from offirl_bench.cli import main

    small = ["--discount", "0.9", "--generator-loss", "weighted_mle", "--updates", "20", "--eval-every", "10"]
    for workers in ("1", "2"):
        command = ["idle-mmd", "--task", "hopper-mixed", *small, "--starts", "15", "--threads", "1"]
        assert main([*command, "--workers", workers, "--out", str(tmp_path / workers)]) == 0
    assert (tmp_path / "2" / "hopper-mixed.csv").read_bytes() == (tmp_path / "1" / "hopper-mixed.csv").read_bytes()


def test_a_target_copy_of_e_and_a_mixture_generator_keep_the_closed_form():
    """``target_tau < 1`` (``w_c`` from a slow copy of E, as C-learning does) and ``mixture > 1`` (a Gaussian
    mixture generator) must still reach the linear-Gaussian system's occupancy."""
    g = 0.5
    idle, generator = trained_idle(g, "weighted_mle", target_tau=0.05, mixture=3)
    assert ratio_correlation(idle, g, np.random.default_rng(1)) > 0.8
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 1.5))


@pytest.mark.parametrize("distances", [False, True])
def test_resampling_the_data_by_e_odds_generates_the_occupancy(distances):
    """``sample_by=resampling``: pairs of ``D`` drawn by E's odds follow the closed-form occupancy (G unused), with
    E reading the squared distance of the future state from the start state too (``evaluator_distances``)."""
    g = 0.5
    idle, generator = trained_idle(
        g, "weighted_mle", sample_by="resampling", resample_pool=POOL, evaluator_distances=distances
    )
    assert ratio_correlation(idle, g, np.random.default_rng(1)) > 0.8
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 0.0, 1.5))
    pool = torch.cat([idle.data[0][:POOL], idle.data[1][:POOL]], -1)
    s_plus, _ = idle.resampled(torch.full((3000, 1), 1.5), pool, generator=generator)
    assert s_plus.mean().item() == pytest.approx(
        true_occupancy_samples(1.5, 3000, np.random.default_rng(3), g).mean(), abs=0.15
    )
    starts, chunked = torch.linspace(-2.0, 2.0, 50)[:, None], []
    for pairs_per_pass in (1, 7 * POOL, 1 << 20):  # a state per pass, 7 states, all at once: the same draws
        idle.hidden_pass_pairs = pairs_per_pass
        chunked.append(idle.resample(starts, None, pool, torch.Generator().manual_seed(4))[0])
    assert all(torch.equal(draws, chunked[0]) for draws in chunked)


def test_draws_with_an_expert_share_take_it_from_the_first_rows_and_none_set_is_uniform():
    generator = torch.Generator().manual_seed(0)
    rows = row_indices(1000, 50_000, generator, expert_rows=200, expert_fraction=0.25)
    assert (rows < 200).sum().item() == 250 and rows.max().item() < 50_000
    for uniform in ({"expert_rows": 0, "expert_fraction": 0.25}, {"expert_rows": 200, "expert_fraction": -1.0}):
        expected = torch.randint(50_000, (1000,), generator=torch.Generator().manual_seed(1))
        assert torch.equal(row_indices(1000, 50_000, torch.Generator().manual_seed(1), **uniform), expected)
    data = linear_gaussian_data(5000, np.random.default_rng(0))
    idle = make_idle(data, 0.5, IdleConfig(expert_fraction=0.5), generator, expert_rows=100)
    batch, pool = idle.batch(data, generator), idle.data_pool(400, generator)
    assert (batch["s_t"].unsqueeze(1) == data["obs"][:100].T).any(1).sum().item() >= 128
    assert (pool[:, :1] == data["obs"][:100].T).any(1).sum().item() >= 200
    idle = make_idle(data, 0.5, IdleConfig(expert_fraction=0.5, expert_draws="conditions"), generator, expert_rows=100)
    batch, pool = idle.batch(data, generator), idle.data_pool(400, generator)
    in_expert = expert_rows_drawn(batch, data["obs"][:100])
    assert in_expert["s_t"] >= 128 and in_expert["s"] >= 128
    assert in_expert["s_plus"] < 40 and in_expert["s_hat"] < 40  # uniform: 2% of 256 expected
    assert (pool[:, :1] == data["obs"][:100].T).any(1).sum().item() < 40
    config = IdleConfig(expert_fraction=0.5, expert_draws="conditions", pairs_expert_fraction=0.25)
    idle = make_idle(data, 0.5, config, generator, expert_rows=100)
    batch, pool = idle.batch(data, generator), idle.data_pool(400, generator)
    assert expert_rows_drawn(batch, data["obs"][:100]) == {"s_t": 128, "s_plus": 64, "s": 128, "s_hat": 64}
    assert (pool[:, :1] == data["obs"][:100].T).any(1).sum().item() == 100


def expert_rows_drawn(batch: dict, expert_obs: torch.Tensor) -> dict:
    """How many of each of the four draws' states in ``batch`` are among the (one-dimensional) ``expert_obs``."""
    keys = ("s_t", "s_plus", "s", "s_hat")
    return {k: (batch[k].unsqueeze(1) == expert_obs.T).any(1).sum().item() for k in keys}


@pytest.mark.parametrize(
    "draws",
    [
        {"expert_draws": "all"},
        {"expert_draws": "conditions"},
        {"expert_draws": "conditions", "pairs_expert_fraction": 0.1},
    ],
    ids=["all", "conditions", "conditions-and-pairs"],
)
def test_an_expert_share_of_the_draws_keeps_the_resampled_occupancy(draws):
    """With half of every draw from a tenth of ``D`` set apart (rows kept with a probability that rises with the
    state, standing in for the expert's), E's odds are relative to the reweighted marginal, and a pool drawn with
    the same share still resamples the closed-form occupancy; with the share in the conditions' draws alone, E's
    odds stay relative to ``D``'s marginal, and a uniform pool resamples it; with a second share in the pairs',
    they are relative to that marginal, and a pool drawn with it resamples it."""
    g, rng = 0.5, np.random.default_rng(0)
    data = linear_gaussian_data(20_000, rng)
    expert = torch.as_tensor(rng.random(20_000) < 0.2 * torch.sigmoid(2 * data["obs"][:, 0]).numpy())
    first = torch.argsort((~expert).float(), stable=True)
    data, expert_rows = {k: v[first] for k, v in data.items()}, int(expert.sum())
    fields = {"sample_by": "resampling", "resample_pool": POOL, "expert_fraction": 0.5, **draws}
    idle, generator = trained_idle(g, "weighted_mle", data=data, expert_rows=expert_rows, **fields)
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 0.0, 1.5))


def test_an_idle_reading_the_first_state_dimensions_keeps_the_closed_form_and_ignores_the_rest():
    """``state_dims=1`` on states with a second dimension of heavy-tailed noise (as Ant's contact forces are to
    its positions and velocities): the resampled pairs' first dimension follows the closed-form occupancy, and E's
    resampling probabilities do not change when the noise of the pool or of the start states does."""
    g, rng = 0.5, np.random.default_rng(0)
    data = linear_gaussian_data(20_000, rng)
    noise = as_tensor(rng.standard_t(2, size=(20_000, 1)))
    data = {**data, "obs": torch.cat([data["obs"], noise], 1), "next_obs": torch.cat([data["next_obs"], noise], 1)}
    config = IdleConfig(lr=1e-3, layers=2, generator_loss="weighted_mle", sample_by="resampling", state_dims=1)
    config.resample_pool = POOL
    generator = torch.Generator().manual_seed(0)
    idle = make_idle(data, g, config, generator)
    policy = lambda s: behaviour_policy(generator)(s[:, :1])  # noqa: E731
    for _ in range(4000):
        idle.update(idle.batch(data, generator), policy, generator)
    for s0 in (-1.5, 1.5):
        starts = torch.tensor([[s0, 0.0]]).repeat(3000, 1)
        s_plus, _ = idle.generate(starts, generator, policy=policy)
        truth = true_occupancy_samples(s0, 3000, np.random.default_rng(2), g)
        assert s_plus[:, 0].mean().item() == pytest.approx(truth.mean(), abs=0.15)
        assert s_plus[:, 0].std().item() == pytest.approx(truth.std(), rel=0.25)
    pool = idle.data_pool(POOL, generator)
    louder = pool.clone()
    louder[:, 1] *= 100
    starts = torch.tensor([[-1.5, 0.0], [1.5, 0.0]])
    quiet = idle.resampling_probabilities(starts, None, pool)
    assert torch.equal(quiet, idle.resampling_probabilities(starts, None, louder))
    assert torch.equal(quiet, idle.resampling_probabilities(starts + torch.tensor([0.0, 30.0]), None, pool))


def test_state_dims_past_the_states_or_without_resampling_are_refused(tiny_suite):
    from baselines.experiments.idle_mmd import in_kernel_units, kernel_scale
    from offirl_bench.data import load_offline_data
    from offirl_bench.tasks import get_task

    with pytest.raises(UserError, match="set sample_by=resampling too"):
        IdleConfig(state_dims=1)
    data = linear_gaussian_data(100, np.random.default_rng(0))
    with pytest.raises(UserError, match="more than the 1 dimensions"):
        make_idle(data, 0.5, IdleConfig(sample_by="resampling", state_dims=2), torch.Generator())
    hopper = load_offline_data(get_task("hopper-mixed")).all()
    scale = kernel_scale(hopper, state_dims=5)
    pairs = np.concatenate([hopper.obs[:7], hopper.action[:7]], 1)
    assert in_kernel_units(pairs, scale).shape == (7, 5 + 3)
    assert np.allclose(in_kernel_units(pairs, scale)[:, 5:], pairs[:, 11:] / scale[11:])
    with pytest.raises(UserError, match="state_dims=12 is more than the 11"):
        kernel_scale(hopper, state_dims=12)


def test_clamped_inputs_keep_the_closed_form_and_ignore_values_beyond_the_clamp():
    """``input_clip`` clamps E's and G's standardised inputs: at 3 standard deviations the linear-Gaussian
    occupancy is still reached, and E gives pairs 5 and 50 standard deviations out the same odds."""
    g = 0.5
    idle, generator = trained_idle(g, "weighted_mle", sample_by="resampling", input_clip=3.0, resample_pool=POOL)
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 0.0, 1.5))
    far = torch.tensor([[5.0], [50.0]])
    with torch.no_grad():
        odds = idle.log_ratio(torch.zeros(2, 1), far, K * far)
    assert odds[0].item() == pytest.approx(odds[1].item())


def test_an_idle_of_future_states_alone_keeps_the_closed_form_and_takes_the_policys_actions():
    """``future=state``: E's odds track ``rho(s+ | s) / P_D(s+)``, G's states follow the occupancy, and every
    sample's action is the policy's (here the behaviour's ``a = K s + N(0, SA^2)``, so ``a+ - K s+`` has spread SA);
    from off-policy data, conditioned on ``(s, a)``, the resampled states still follow the target's occupancy."""
    g = 0.5
    idle, generator = trained_idle(g, "weighted_mle", future="state")
    assert ratio_correlation(idle, g, np.random.default_rng(1)) > 0.8
    policy = behaviour_policy(generator)
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 0.0, 1.5), policy=policy)
    s_plus, a_plus = idle.generate(torch.full((3000, 1), 1.5), generator, policy=policy)
    assert (a_plus - K * s_plus).std().item() == pytest.approx(SA, rel=0.1)
    with pytest.raises(ValueError, match="needs the policy"):
        idle.generate(torch.zeros(3, 1), generator)
    data = off_policy_data(20_000, np.random.default_rng(0))
    fields = {"condition": "state_action", "clip_scale": 10.0, "sample_by": "resampling", "future": "state"}
    fields["resample_pool"] = POOL
    idle, generator = trained_idle(g, "weighted_mle", data=data, **fields)
    for s0 in (-1.5, 1.5):
        generated, _ = idle.generate(torch.full((3000, 1), s0), generator, policy=behaviour_policy(generator))
        truth = true_occupancy_samples(s0, 3000, np.random.default_rng(2), g)
        assert generated.mean().item() == pytest.approx(truth.mean(), abs=0.15)


def absorbing_occupancy_samples(s0: float, n: int, rng, g: float, edge: float) -> np.ndarray:
    """Monte Carlo ``rho_g(. | s0)`` of the linear-Gaussian system whose episodes end (and stay) past ``edge``."""
    samples = np.empty(n)
    for i in range(n):
        s = s0
        for _ in range(rng.geometric(1 - g)):
            s = A * s + B * (K * s + SA * rng.normal()) + SE * rng.normal()
            if s > edge:
                break
        samples[i] = s
    return samples


def test_an_absorbing_terminal_state_keeps_the_mass_the_dropped_one_loses():
    """Episodes end where ``s' > 0.6`` (19% of transitions): ``terminal=absorbing`` matches the Monte Carlo
    occupancy's means (within 0.08); the paper's ``dropped`` under-weights the futures that end (0.20 low from
    ``s0 = 1.5``, measured)."""
    g, edge = 0.8, 0.6
    data = linear_gaussian_data(20_000, np.random.default_rng(0))
    data["done"] = (data["next_obs"][:, 0] > edge).float()
    error = {}
    for terminal in ("dropped", "absorbing"):
        idle, generator = trained_idle(g, "weighted_mle", data=data, terminal=terminal)
        for s0 in (0.0, 1.5):
            generated, _ = idle.generate(torch.full((3000, 1), s0), generator)
            truth = absorbing_occupancy_samples(s0, 3000, np.random.default_rng(2), g, edge)
            error[terminal, s0] = abs(generated.mean().item() - truth.mean())
    assert error["absorbing", 0.0] < 0.08 and error["absorbing", 1.5] < 0.08
    assert error["dropped", 1.5] > 0.15


def test_terminal_states_among_the_pairs_let_a_resampling_reach_them():
    """Episodes end where ``s' > 0.6`` and no state of ``D`` is past it, as no state of Hopper's data is a terminal
    one. With ``terminal_pairs`` a resampling returns terminal states about as often as the Monte Carlo occupancy
    ends in one (measured: 0.04 and 0.08 too seldom; asserted within 0.1), and its mean matches (within 0.08);
    without, it can return none, and its mean is low by 0.16-0.20 (asserted: more than 0.12)."""
    g, edge = 0.8, 0.6
    data = linear_gaussian_data(40_000, np.random.default_rng(0))
    data = {k: v[data["obs"][:, 0] <= edge] for k, v in data.items()}
    data["done"] = (data["next_obs"][:, 0] > edge).float()
    fields = {"sample_by": "resampling", "resample_pool": POOL, "terminal": "absorbing", "clip_scale": 10.0}
    stats = {}
    for with_terminals in (True, False):
        idle, generator = trained_idle(
            g, "weighted_mle", data=data, terminated=lambda s: s[..., 0] > edge, terminal_pairs=with_terminals, **fields
        )
        for s0 in (0.0, 0.5):
            generated, _ = idle.generate(torch.full((3000, 1), s0), generator, policy=behaviour_policy(generator))
            truth = absorbing_occupancy_samples(s0, 3000, np.random.default_rng(2), g, edge)
            at_terminal = (generated[:, 0] > edge).float().mean().item()
            stats[with_terminals, s0] = generated.mean().item() - truth.mean(), at_terminal - (truth > edge).mean()
    for s0 in (0.0, 0.5):
        assert abs(stats[True, s0][0]) < 0.08 and abs(stats[True, s0][1]) < 0.1
        assert stats[False, s0][0] < -0.12


def test_terminal_pairs_need_an_absorbing_terminal_state():
    with pytest.raises(UserError, match="set terminal=absorbing too"):
        IdleConfig(terminal_pairs=True)


def test_one_composed_learner_serves_every_discount_above_its_own():
    from baselines.experiments.idle_mmd import discounts_by_learner

    assert discounts_by_learner(IdleConfig(compose_from=0.9), [0.9, 0.99]) == [[0.9, 0.99]]
    assert discounts_by_learner(IdleConfig(), [0.9, 0.99]) == [[0.9], [0.99]]
    idle, _ = trained_idle(0.99, "weighted_mle", updates=1, compose_from=0.5)
    assert idle.continuation(0.5) == 0 and idle.continuation(0.9) == pytest.approx(0.8)
    with pytest.raises(ValueError, match="cannot sample"):
        idle.continuation(0.3)


def exact_occupancy_sampler(g: float, generator: torch.Generator):
    """``(s+, a+) ~ rho_g(. | s)`` of the linear-Gaussian system, drawn exactly for a batch of raw states."""

    def sample(s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k = (torch.rand(s.shape, generator=generator).log() / np.log(g)).floor() + 1  # steps: Geometric(1 - g)
        mean, var = C**k * s, Q * (1 - C ** (2 * k)) / (1 - C**2)
        s_plus = mean + var.sqrt() * torch.randn(s.shape, generator=generator)
        return s_plus, K * s_plus

    return sample


def test_composing_an_exact_short_horizon_occupancy_gives_the_long_one():
    """``N ~ Geometric((1 - g) / (1 - g1))`` applications of the exact ``g1 = 0.5`` occupancy are ``g = 0.95``'s."""
    from baselines.idle import compose

    generator = torch.Generator().manual_seed(0)
    g1, g = 0.5, 0.95
    rng = np.random.default_rng(2)
    for s0 in (-2.0, 2.0):
        s_plus, _ = compose(exact_occupancy_sampler(g1, generator), torch.full((20_000, 1), s0), 0.9, generator)
        truth = true_occupancy_samples(s0, 20_000, rng, g)
        assert s_plus.mean().item() == pytest.approx(truth.mean(), abs=0.02)
        assert s_plus.std().item() == pytest.approx(truth.std(), rel=0.03)
        single, _ = exact_occupancy_sampler(g1, generator)(torch.full((20_000, 1), s0))
        assert abs(single.mean().item() - truth.mean()) > 0.3, "one application alone must be far from g's"


def test_an_idle_learnt_at_a_short_discount_and_composed_matches_the_long_occupancy():
    """``compose_from=0.5``: E and G learn ``g1 = 0.5`` (their clip and fixed point are ``g1``'s), and
    ``generate`` at ``g = 0.9`` matches the closed form."""
    g = 0.9
    idle, generator = trained_idle(g, "weighted_mle", compose_from=0.5)
    assert idle.discount == 0.5 and idle.continue_probability == pytest.approx(0.8)
    assert ratio_correlation(idle, 0.5, np.random.default_rng(1)) > 0.8
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 1.5))


def test_a_composed_sample_stays_at_the_terminal_state_it_reaches():
    from baselines.idle import compose

    def step(s):  # one state further each application
        return s + 1, torch.zeros_like(s)

    generator = torch.Generator().manual_seed(0)
    s_plus, _ = compose(step, torch.zeros(2000, 1), 0.99, generator, terminated=lambda s: (s >= 3).squeeze(-1))
    assert s_plus.max().item() == 3 and (s_plus == 3).float().mean().item() > 0.95


def evaluator_weight_norm(idle) -> float:
    return torch.cat([p.detach().flatten() for p in idle.evaluator.parameters()]).norm().item()


def test_weight_decay_on_e_keeps_the_closed_form_and_shrinks_its_weights():
    """``evaluator_weight_decay`` (L2 on E's weights) still tracks the linear-Gaussian occupancy ratio, and E's
    weights end smaller than the same training's without it."""
    g = 0.5
    idle, _ = trained_idle(g, "weighted_mle", evaluator_weight_decay=1e-3)
    assert ratio_correlation(idle, g, np.random.default_rng(1)) > 0.8
    plain, _ = trained_idle(g, "weighted_mle", updates=300)
    decayed, _ = trained_idle(g, "weighted_mle", updates=300, evaluator_weight_decay=0.1)
    assert evaluator_weight_norm(decayed) < 0.9 * evaluator_weight_norm(plain)


def centred_ratio_correlation(idle, g: float, rng, states: int = 20, futures: int = 200) -> float:
    """The correlation of E's log-ratio with the true one over futures of each state, both centred per state:
    a log-ratio known up to a constant per state (InfoNCE's) scores as one known exactly."""
    s = np.repeat(rng.normal(size=(states, 1)), futures, 0)
    s_plus = rng.normal(size=(states * futures, 1))
    with torch.no_grad():
        predicted = idle.log_ratio(as_tensor(s), as_tensor(s_plus), as_tensor(K * s_plus)).numpy()
    truth = true_log_ratio(s, s_plus, g).reshape(-1)
    predicted, truth = (x.reshape(states, futures) for x in (predicted, truth))
    centred = [x - x.mean(1, keepdims=True) for x in (predicted, truth)]
    return np.corrcoef(centred[0].reshape(-1), centred[1].reshape(-1))[0, 1]


def test_td_infonce_logits_track_the_occupancy_ratio_and_its_odds_train_the_generator():
    """``evaluator_loss=td_infonce``: E's logits track the closed-form log-ratio up to a constant per state, pairs
    of ``D`` resampled by them follow the occupancy, and so do G's samples, trained on odds normalised over the
    negatives."""
    g = 0.5
    idle, generator = trained_idle(g, "weighted_mle", 1500, evaluator_loss="td_infonce", lam=0, negatives=32)
    assert centred_ratio_correlation(idle, g, np.random.default_rng(1)) > 0.9
    assert_generates_the_occupancy(idle, generator, g, starts=(-1.5, 0.0, 1.5))
    pool = torch.cat([idle.data[0][:1024], idle.data[1][:1024]], -1)
    s_plus, _ = idle.resampled(torch.full((1000, 1), 1.5), pool, generator=generator)
    truth = true_occupancy_samples(1.5, 3000, np.random.default_rng(3), g)
    assert s_plus.mean().item() == pytest.approx(truth.mean(), abs=0.15)


def test_td_infonce_leaves_an_unread_generator_untrained():
    """With ``sample_by=resampling`` nothing reads G, so ``td_infonce`` does not train it."""
    idle, _ = trained_idle(0.5, "weighted_mle", 20, sample_by="resampling", evaluator_loss="td_infonce", lam=0)
    data, seeded = linear_gaussian_data(20_000, np.random.default_rng(0)), torch.Generator().manual_seed(0)
    untrained = make_idle(data, 0.5, idle.config, seeded)
    assert all(torch.equal(a, b) for a, b in zip(idle.generator_net.parameters(), untrained.generator_net.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(idle.evaluator.parameters(), untrained.evaluator.parameters()))


def test_td_infonce_refuses_the_classifiers_adversarial_term():
    with pytest.raises(UserError, match="lam"):
        IdleConfig(evaluator_loss="td_infonce")


def test_expert_draws_without_an_expert_share_or_a_pairs_share_under_all_is_refused():
    with pytest.raises(UserError, match="set expert_fraction too"):
        IdleConfig(expert_draws="conditions")
    with pytest.raises(UserError, match="set expert_draws=conditions too"):
        IdleConfig(expert_fraction=0.25, pairs_expert_fraction=0.05)


@pytest.mark.parametrize("condition", ["state", "state_action"])
@pytest.mark.parametrize("distances", [False, True])
def test_logits_over_every_pair_equal_e_on_the_concatenated_rows(condition, distances):
    """``_logits_over`` applies E's first layer to conditions and pairs apart; it must give E's logits of the
    concatenated rows, with clamped inputs and with the squared distances too, in one pass or a few states at a
    time."""
    data = linear_gaussian_data(1000, np.random.default_rng(0))
    config = IdleConfig(condition=condition, input_clip=1.0, target_tau=0.5, evaluator_distances=distances)
    idle = make_idle(data, 0.5, config, torch.Generator().manual_seed(0))
    s, a, pairs = 3 * torch.randn(7, 1), torch.randn(7, 1), 3 * torch.randn(5, 2)
    with torch.no_grad():
        split = idle._logits_over(s, a, pairs)
        rows = idle.logits(s.repeat_interleave(5, 0), pairs.repeat(7, 1), a.repeat_interleave(5, 0)).view(7, 5)
        in_passes = idle._logits_over(s, a, pairs, pairs_per_pass=12)  # two states per pass, the last alone
    torch.testing.assert_close(split, rows)
    torch.testing.assert_close(in_passes, split)
    assert idle._logits_over(s[:0], a[:0], pairs, pairs_per_pass=12).shape == (0, 5)
