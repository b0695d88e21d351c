"""One conformance test run over every registered agent, plus agent resolution."""

from pathlib import Path

import numpy as np
import pytest

from offirl_bench.agents import registered_agents, resolve_agent, uses_true_reward
from offirl_bench.config import make_config
from offirl_bench.data import load_offline_data
from offirl_bench.errors import UserError
from offirl_bench.logger import Logger
from offirl_bench.tasks import get_task

AGENTS = sorted(registered_agents())
EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "linear_agent.py"


def fit_smoke(name, data, run_dir, seed=0):
    cls = resolve_agent(name)
    agent = cls(make_config(cls.Config, "smoke"), seed=seed, device="cpu")
    logger = Logger(run_dir, quiet=True)
    agent.fit(data, logger=logger)
    logger.close()
    return agent


@pytest.fixture(scope="module")
def mixed_data(tiny_suite):
    return {
        True: load_offline_data(get_task("hopper-mixed"), with_rewards=True),
        False: load_offline_data(get_task("hopper-mixed"), with_rewards=False),
    }


@pytest.mark.parametrize("name", AGENTS)
def test_agent_conformance(name, mixed_data, tmp_path):
    cls = resolve_agent(name)
    data = mixed_data[uses_true_reward(cls)]
    agent = fit_smoke(name, data, tmp_path / "a")
    obs = data.exploratory.obs[:17]
    actions = agent.act(obs)
    assert actions.shape == (17, data.act_dim)
    assert np.all(actions >= data.action_low) and np.all(actions <= data.action_high)
    agent.save(tmp_path / "agent.pt")
    loaded = cls.load(tmp_path / "agent.pt", device="cpu")
    assert np.array_equal(loaded.act(obs), actions)
    again = fit_smoke(name, data, tmp_path / "b")
    assert np.array_equal(again.act(obs), actions), "a fixed seed must give the same agent"
    if callable(getattr(agent, "cost", None)):
        cost = agent.cost(obs, data.exploratory.action[:17])
        assert cost.shape == (17,) and np.all((cost >= 0) & (cost <= 1))


def test_reference_agents_are_registered():
    assert {"bc", "combo", "oril", "tgr", "cameron"} <= set(AGENTS)
    assert not uses_true_reward(resolve_agent("bc"))


@pytest.mark.parametrize(
    "spec, message",
    [
        ("bcc", "did you mean bc"),
        ("nosuchmodule:X", "cannot import"),
        ("examples/nothere.py:X", "does not exist"),
        (f"{EXAMPLE}:Nope", "has no class"),
        ("offirl_bench.tasks:TaskSpec", "is not an agent"),
    ],
)
def test_bad_agent_specs(spec, message):
    with pytest.raises(UserError, match=message):
        resolve_agent(spec)


def test_example_file_agent_resolves():
    cls = resolve_agent(f"{EXAMPLE}:LinearAgent")
    assert cls.__name__ == "LinearAgent"


def test_learned_cost_reward_charges_terminations_the_absorbing_cost(mixed_data, tmp_path):
    import torch

    agent = fit_smoke("oril", mixed_data[False], tmp_path)
    obs = torch.as_tensor(mixed_data[False].exploratory.obs[:4])
    action = torch.as_tensor(mixed_data[False].exploratory.action[:4])
    done = torch.tensor([0.0, 1.0, 0.0, 1.0])
    reward = agent.reward({"obs": obs, "action": action, "done": done})
    plain = -agent.cost_net(obs, action).detach()
    gamma = agent.config.gamma
    assert torch.allclose(reward, plain - done * gamma / (1 - gamma) * agent.config.absorbing_cost)


@pytest.mark.parametrize("non_negative", [True, False])
def test_oril_pu_risk_is_bounded_below_only_with_the_correction(non_negative, mixed_data):
    """A classifier that separates expert from exploratory pairs ever more surely drives the plain PU risk
    down without bound; the non-negative risk (ORIL's default) stays at or above zero."""
    import torch

    cls = resolve_agent("oril")
    agent = cls(make_config(cls.Config, "smoke", [f"non_negative={non_negative}"]), seed=0, device="cpu")
    dims = mixed_data[False]
    expert = {"obs": torch.zeros(8, dims.obs_dim), "action": torch.zeros(8, dims.act_dim)}
    exploratory = {"obs": torch.ones(8, dims.obs_dim), "action": torch.zeros(8, dims.act_dim)}
    losses = []
    for sureness in (10.0, 100.0):
        agent.cost_net = type("Sure", (), {"logits": lambda self, obs, action, s=sureness: (2 * obs[:, 0] - 1) * s})()
        losses.append(agent.cost_loss(expert, exploratory).item())
    if non_negative:
        assert min(losses) >= 0
    else:
        assert losses[1] < losses[0] < 0 and losses[1] < -40


@pytest.mark.parametrize("form", ["minus_cost", "gail", "airl"])
def test_reward_forms_are_the_named_functions_of_the_cost(form, mixed_data, tmp_path):
    import torch

    from baselines.cost import absorbing_reward

    agent = fit_smoke("oril", mixed_data[False], tmp_path)
    agent.config.reward_form = form
    obs = torch.as_tensor(mixed_data[False].exploratory.obs[:4])
    action = torch.as_tensor(mixed_data[False].exploratory.action[:4])
    c = agent.cost_net(obs, action).detach().double()
    expected = {"minus_cost": -c, "gail": -torch.log(c), "airl": torch.log(1 - c) - torch.log(c)}[form]
    reward = agent.reward({"obs": obs, "action": action, "done": torch.zeros(4)})
    assert torch.allclose(reward.double(), expected, atol=1e-5)
    assert absorbing_reward(0.5, form) == pytest.approx({"minus_cost": -0.5, "gail": np.log(2), "airl": 0.0}[form])
    # the absorbing state is the worst a step can be: no visited pair's reward is below it
    assert absorbing_reward(1.0, form) <= reward.min().item()


@pytest.mark.parametrize("name", ["combo", "cameron"])
def test_bfloat16_learner_trains_and_acts_in_float32(name, mixed_data, tmp_path):
    import dataclasses

    cls = resolve_agent(name)
    config = dataclasses.replace(make_config(cls.Config, "smoke"), precision="bfloat16")
    agent = cls(config, seed=0, device="cpu")
    logger = Logger(tmp_path, quiet=True)
    agent.fit(mixed_data[cls.uses_true_reward], logger=logger)
    actions = agent.act(mixed_data[False].expert.obs[:8])
    assert actions.dtype == np.float32 and np.isfinite(actions).all()


@pytest.mark.parametrize(
    "scores, positive, auc",
    [
        ([0.9, 0.8, 0.2, 0.1], [True, True, False, False], 1.0),  # perfect ranking
        ([0.1, 0.2, 0.8, 0.9], [True, True, False, False], 0.0),  # perfectly wrong
        ([0.9, 0.2, 0.8, 0.1], [True, True, False, False], 0.75),  # 3 of the 4 (positive, negative) pairs in order
        ([0.5, 0.5, 0.5, 0.5], [True, False, True, False], 0.5),  # all ties count half
    ],
)
def test_roc_auc_on_hand_computed_cases(scores, positive, auc):
    from offirl_bench.reward_quality import roc_auc

    assert roc_auc(np.array(scores), np.array(positive)) == pytest.approx(auc)


def test_expert_fraction_sets_apart_that_share_of_the_real_rows():
    import dataclasses

    from baselines.combo import ComboConfig
    from baselines.dynamics import DynamicsConfig, DynamicsEnsemble
    from baselines.experiments.bench import ACT_DIM, OBS_DIM, synthetic_hopper_data, synthetic_learner

    data = synthetic_hopper_data(rows=1000)
    data.obs[:100, 0] = 1000.0  # the first 100 rows stand for D_E
    model = DynamicsEnsemble(
        OBS_DIM, ACT_DIM, DynamicsConfig(members=2, elites=1, hidden=8, layers=1), with_reward=True
    )
    for fraction, expected in ((0.25, 16), (-1.0, None)):
        config = dataclasses.replace(make_config(ComboConfig, "smoke"), expert_fraction=fraction)
        learner = synthetic_learner(config, data, model, expert_rows=100)
        from_expert = int((learner.sample_real(64)["obs"][:, 0] == 1000.0).sum())
        assert from_expert == expected if expected is not None else from_expert < 16
