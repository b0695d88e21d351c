"""The dynamics ensemble: it learns a known system, its bfloat16 mode agrees with float32, and its cache."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from baselines.dynamics import (
    DynamicsConfig,
    DynamicsEnsemble,
    cache_path,
    cached_dynamics,
    gaussian_nll,
    holdout_error,
    train_dynamics,
)
from offirl_bench.data import Transitions

SMALL = {
    "members": 3,
    "elites": 2,
    "hidden": 32,
    "layers": 3,
    "updates_per_epoch": 100,
    "max_epochs": 8,
    "holdout": 200,
}


def linear_system(rows: int = 2000, seed: int = 0) -> Transitions:
    """``s' = s + 0.1 A s + 0.1 B a`` with a little noise: a system whose true next state is known."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(rows, 4)).astype(np.float32)
    action = rng.uniform(-1, 1, (rows, 2)).astype(np.float32)
    a, b = rng.normal(size=(4, 4)) * 0.3, rng.normal(size=(2, 4))
    next_obs = (obs + 0.1 * (obs @ a + action @ b) + 0.001 * rng.normal(size=obs.shape)).astype(np.float32)
    zeros = np.zeros(rows)
    return Transitions(
        obs=obs,
        action=action,
        next_obs=next_obs,
        terminated=zeros.astype(bool),
        truncated=zeros.astype(bool),
        timestep=zeros.astype(np.int64),
        episode_id=zeros.astype(np.int64),
        episode_starts=obs[:1],
    )


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_the_ensemble_learns_a_linear_system(precision):
    data = linear_system()
    delta_variance = float(np.var(data.next_obs - data.obs))
    model, report = train_dynamics(
        data, DynamicsConfig(**SMALL, precision=precision), with_reward=False, seed=0, device=torch.device("cpu")
    )
    assert report["holdout_mse"] < 0.01 * delta_variance
    assert 1 <= report["epochs"] <= SMALL["max_epochs"]
    assert report["updates"] == report["epochs"] * SMALL["updates_per_epoch"]
    history = report["best_holdout_mse_by_epoch"]
    assert len(history) == report["epochs"] and min(history) <= min(report["holdout_mse_members"])
    predicted = model.mean_step(torch.as_tensor(data.obs[:500]), torch.as_tensor(data.action[:500])).numpy()
    assert np.mean((predicted - data.next_obs[:500]) ** 2) < 0.01 * delta_variance


def test_bfloat16_hidden_layers_agree_with_float32_on_the_same_weights():
    torch.manual_seed(0)
    exact = DynamicsEnsemble(4, 2, DynamicsConfig(**SMALL), with_reward=True)
    fast = DynamicsEnsemble(4, 2, DynamicsConfig(**SMALL, precision="bfloat16"), with_reward=True)
    fast.load_state_dict(exact.state_dict())
    obs, action = torch.randn(256, 4), torch.randn(256, 2)
    with torch.no_grad():
        (mean, logvar), (fast_mean, fast_logvar) = exact(obs, action), fast(obs, action)
    assert fast_mean.dtype == torch.float32
    assert not torch.equal(mean, fast_mean)
    assert torch.allclose(mean, fast_mean, atol=0.02 * float(mean.abs().max()))
    assert torch.allclose(logvar, fast_logvar, atol=0.05)


def test_an_unknown_precision_or_holdout_score_is_refused():
    with pytest.raises(ValueError, match="precision"):
        DynamicsConfig(precision="float16")
    with pytest.raises(ValueError, match="holdout_score"):
        DynamicsConfig(holdout_score="median")


def test_the_state_and_reward_score_weighs_the_reward_as_much_as_the_whole_state():
    model = DynamicsEnsemble(4, 2, DynamicsConfig(**SMALL), with_reward=True)
    obs, action = torch.randn(64, 4), torch.randn(64, 2)
    with torch.no_grad():
        mean, _ = model(obs, action)
    offset = torch.tensor([1.0, 1.0, 1.0, 1.0, 3.0])  # every state output off by 1, the reward by 3
    target = mean[0] + offset
    member_0 = [float(holdout_error(model, obs, action, target, score)[0]) for score in ("mean", "state_and_reward")]
    assert member_0 == pytest.approx([(4 * 1 + 9) / 5, 1 + 9], rel=1e-5)


def test_beta_nll_gives_the_means_the_gradient_of_the_squared_error_at_beta_1():
    torch.manual_seed(0)
    target, logvar = torch.randn(3, 16, 5), torch.randn(3, 16, 5)
    gradients = {}
    for beta in (0.0, 1.0):
        mean = torch.randn(3, 16, 5, generator=torch.Generator().manual_seed(1)).requires_grad_()
        gaussian_nll(mean, logvar, target, beta).backward()
        gradients[beta] = mean.grad
    residual = torch.randn(3, 16, 5, generator=torch.Generator().manual_seed(1)) - target
    assert torch.allclose(gradients[0.0], 2 * residual * torch.exp(-logvar) / 80)
    assert torch.allclose(gradients[1.0], 2 * residual / 80)


def floor_gradient(bounds_weight: str, variance: float, beta: float = 0.5) -> torch.Tensor:
    """The loss's gradient on ``min_logvar`` of an ensemble of SMALL whose means are exact and whose predicted
    log-variances all sit at the floor ``log(variance)`` (``max_logvar`` far below it, as beta-NLL left Ant's)."""
    config = DynamicsConfig(**SMALL, nll_beta=beta, bounds_weight=bounds_weight)
    model = DynamicsEnsemble(obs_dim=4, act_dim=1, config=config, with_reward=True)
    with torch.no_grad():
        model.max_logvar.fill_(-40.0)
        model.min_logvar.fill_(float(np.log(variance)))
    obs, action = torch.randn(64, 4, generator=torch.Generator().manual_seed(0)), torch.zeros(64, 1)
    with torch.no_grad():
        exact = model(obs, action)[0]
    model.loss(obs, action, exact).backward()
    return model.min_logvar.grad.flatten()


def test_the_constant_bound_term_sets_beta_nll_s_variance_floor_whatever_the_error():
    members, outputs, beta = SMALL["members"], 5, 0.5
    floor = (0.01 * outputs / members) ** (1 / beta)  # where members / outputs * var^beta = 0.01
    assert torch.allclose(floor_gradient("constant", floor), torch.zeros(outputs), atol=1e-6)
    assert (floor_gradient("constant", floor / 4) < 0).all()  # below it, the floor is pushed back up
    weighted = floor_gradient("nll_beta", floor / 4)  # weighted, an exact fit pushes the floor down, as at beta 0
    expected = (floor / 4) ** beta * (members / outputs - 0.01)
    assert torch.allclose(weighted, torch.full((outputs,), expected), rtol=1e-4)


def test_both_bound_weights_are_the_same_at_beta_0():
    assert torch.equal(floor_gradient("constant", 0.1, beta=0.0), floor_gradient("nll_beta", 0.1, beta=0.0))


def test_fields_added_later_keep_the_cache_key_of_the_ensembles_cached_before_them_at_their_defaults():
    data = linear_system(rows=100)
    config = DynamicsConfig(**{**SMALL, "max_epochs": 1, "updates_per_epoch": 2})
    # the key cached_dynamics gave this ensemble at db8c290, before holdout_score and nll_beta existed
    assert cache_path(data, "Hopper-v5", config, False, 0).name == "Hopper-v5-e1a6e0e09dffae50e99a.pt"
    changes = (
        {"holdout_score": "state_and_reward"},
        {"nll_beta": 0.5},
        {"precision": "bfloat16"},
        {"nll_beta": 0.5, "bounds_weight": "nll_beta"},
    )
    for change in changes:
        other = cache_path(data, "Hopper-v5", dataclasses.replace(config, **change), False, 0)
        assert other.name != "Hopper-v5-e1a6e0e09dffae50e99a.pt"
    same = cache_path(data, "Hopper-v5", dataclasses.replace(config, bounds_weight="nll_beta"), False, 0)
    assert same.name == "Hopper-v5-e1a6e0e09dffae50e99a.pt", "at nll_beta 0 both bound weights train one ensemble"


def test_the_report_records_the_holdout_score_the_run_stopped_on():
    data = linear_system(rows=600)
    data.reward = np.where(data.obs[:, 0] > 0, 5.0, -5.0).astype(np.float32)  # a reward far harder than the state
    config = DynamicsConfig(**{**SMALL, "max_epochs": 2, "updates_per_epoch": 20})
    scores = {}
    for score in ("mean", "state_and_reward"):
        _, report = train_dynamics(
            data, dataclasses.replace(config, holdout_score=score), True, seed=0, device=torch.device("cpu")
        )
        assert report["holdout_score"] == score and len(report["holdout_mse_members"]) == config.members
        scores[score] = report["best_holdout_mse_by_epoch"][-1]
    assert scores["state_and_reward"] > 2 * scores["mean"]


def test_a_trained_ensemble_is_cached_per_config(tmp_path, monkeypatch):
    monkeypatch.setenv("OFFIRL_BENCH_CACHE", str(tmp_path))
    data, cpu = linear_system(rows=600), torch.device("cpu")
    config = DynamicsConfig(**{**SMALL, "max_epochs": 1, "updates_per_epoch": 5})
    first, report = cached_dynamics(data, "Hopper-v5", config, False, 0, cpu)
    again, cached_report = cached_dynamics(data, "Hopper-v5", config, False, 0, cpu)
    _, other_report = cached_dynamics(
        data, "Hopper-v5", dataclasses.replace(config, precision="bfloat16"), False, 0, cpu
    )
    assert (report["cached"], cached_report["cached"], other_report["cached"]) == (False, True, False)
    obs, action = torch.as_tensor(data.obs), torch.as_tensor(data.action)
    assert torch.equal(first.mean_step(obs, action), again.mean_step(obs, action))
    assert len(list((tmp_path / "dynamics").glob("*.pt"))) == 2
    target = torch.as_tensor(data.next_obs - data.obs)
    assert holdout_error(again, obs, action, target).shape == (config.members,)
