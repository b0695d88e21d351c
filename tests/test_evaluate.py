"""The one evaluation protocol."""

import numpy as np
import pytest

from offirl_bench.errors import UserError
from offirl_bench.evaluate import EvalProtocol, episode_returns, evaluate, normalized_score


def zero_policy(obs):
    return np.zeros((len(obs), 3), dtype=np.float32)


def test_every_episode_runs_to_its_end_in_seed_order():
    seeds = [5, 6, 7, 8, 9]
    returns, lengths, _ = episode_returns(zero_policy, "Hopper-v5", {}, seeds, num_envs=2)
    one_by_one = [episode_returns(zero_policy, "Hopper-v5", {}, [s], num_envs=1) for s in seeds]
    assert np.allclose(returns, [r[0][0] for r in one_by_one])
    assert list(lengths) == [r[1][0] for r in one_by_one]
    assert len(set(lengths)) > 1, "episodes of different lengths must all be counted"


def test_evaluation_is_deterministic_and_normalised():
    protocol = EvalProtocol(episodes=4, first_seed=100, num_envs=3)
    first = evaluate(zero_policy, "Hopper-v5", {}, protocol, ref_min=0.0, ref_max=200.0)
    second = evaluate(zero_policy, "Hopper-v5", {}, protocol, ref_min=0.0, ref_max=200.0)
    assert first == second
    assert first["normalized_score"] == pytest.approx(first["mean_return"] / 2)


def test_normalised_score_is_d4rl_formula():
    assert normalized_score(-20.0, -20.0, 180.0) == 0.0
    assert normalized_score(180.0, -20.0, 180.0) == 100.0
    assert normalized_score(80.0, -20.0, 180.0) == 50.0


def test_ensemble_linear_equals_separate_layers_and_log_prob_matches_sample():
    import torch

    from offirl_bench.nn import EnsembleLinear, SquashedGaussianActor

    torch.manual_seed(0)
    layer = EnsembleLinear(3, 5, 4)
    x = torch.randn(3, 7, 5)
    separate = torch.stack([x[m] @ layer.weight[m] + layer.bias[m] for m in range(3)])
    assert torch.allclose(layer(x), separate, atol=1e-6)
    actor = SquashedGaussianActor(4, 2, 16, 2)
    obs = torch.randn(64, 4)
    action, log_prob = actor.sample(obs)
    assert torch.allclose(actor.log_prob(obs, action), log_prob, atol=1e-3)
    assert action.abs().max() <= 1


@pytest.mark.parametrize(
    "bad_act, message",
    [
        (lambda obs: np.zeros((len(obs), 3)).tolist(), "returned a list"),
        (lambda obs: np.zeros((len(obs), 2)), "returned shape"),
        (lambda obs: np.full((len(obs), 3), np.nan), "non-finite"),
        (lambda obs: np.full((len(obs), 3), np.inf), "non-finite"),
    ],
)
def test_what_act_returns_is_checked_at_the_first_call(bad_act, message):
    with pytest.raises(UserError, match=message):
        evaluate(bad_act, "Hopper-v5", {}, EvalProtocol(episodes=2, num_envs=2))


def test_cost_saturation_is_the_share_of_visited_pairs_above_the_threshold():
    protocol = EvalProtocol(episodes=2, first_seed=3, num_envs=2)
    result = evaluate(
        zero_policy, "Hopper-v5", {}, protocol, cost_fn=lambda obs, act: np.where(obs[:, 0] > 1.25, 1.0, 0.5)
    )
    returns, lengths, costs = episode_returns(
        zero_policy, "Hopper-v5", {}, protocol.seeds(), 2, lambda obs, act: obs[:, 0]
    )
    assert len(costs) == sum(lengths)
    assert result["cost_saturation"] == pytest.approx(np.mean(costs > 1.25))
    assert result["mean_cost"] == pytest.approx(np.mean(np.where(costs > 1.25, 1.0, 0.5)))


def test_mujoco_notices_about_gymnasiums_models_are_left_out_and_others_kept(capfd):
    from offirl_bench.envs import _print_mujoco_warning, make_env

    make_env("HalfCheetah-v5").reset(seed=0)
    assert "settotalmass" not in capfd.readouterr().err
    _print_mujoco_warning("Nan, Inf or huge value in QACC at DOF 0")
    assert "QACC" in capfd.readouterr().err
