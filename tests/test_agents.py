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


def fit_smoke(name, data, run_dir, seed=0, overrides=()):
    cls = resolve_agent(name)
    agent = cls(make_config(cls.Config, "smoke", list(overrides)), seed=seed, device="cpu")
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


@pytest.mark.parametrize("name", ["bc", "combo", "oril", "tgr", "cameron"])
def test_reference_agents_draw_nothing_from_the_global_rng(name, mixed_data, tmp_path):
    """The seeding rule: one generator per run, made from the agent's seed; the global RNG's state is irrelevant."""
    import torch

    data = mixed_data[uses_true_reward(resolve_agent(name))]
    obs = data.exploratory.obs[:17]
    actions = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        np.random.seed(global_seed)
        actions.append(fit_smoke(name, data, tmp_path / f"run-{global_seed}").act(obs))
    assert np.array_equal(*actions)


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
    reward = agent.learned_cost.reward({"obs": obs, "action": action, "done": done})
    plain = -agent.learned_cost.net(obs, action).detach()
    gamma = agent.config.learner.gamma
    assert torch.allclose(reward, plain - done * gamma / (1 - gamma) * agent.config.absorbing_cost)


def test_the_cost_gradient_penalty_of_a_linear_logit_is_its_squared_weight_norm(mixed_data):
    import torch

    from baselines.common import data_dims
    from baselines.cost import LearnedCost

    cls = resolve_agent("oril")
    config = make_config(cls.Config, "smoke", ["cost_gradient_penalty=10"])
    cost = LearnedCost(data_dims(mixed_data[False]), config, torch.Generator().manual_seed(0))
    w_obs, w_action = torch.randn(mixed_data[False].obs_dim), torch.randn(mixed_data[False].act_dim)
    cost.net = type("Linear", (), {"logits": lambda self, obs, action: obs @ w_obs + action @ w_action + 3.0})()
    batch = {k: torch.as_tensor(getattr(mixed_data[False].exploratory, k)[:16]) for k in ("obs", "action")}
    expert = {k: torch.as_tensor(getattr(mixed_data[False].expert, k)[:16]) for k in ("obs", "action")}
    penalty = cost.gradient_penalty(expert, batch)
    assert penalty.item() == pytest.approx((w_obs.square().sum() + w_action.square().sum()).item(), rel=1e-5)


def test_the_gradient_penalty_flattens_the_cost(mixed_data, tmp_path):
    import torch

    obs = torch.as_tensor(mixed_data[False].exploratory.obs[:64])
    action = torch.as_tensor(mixed_data[False].exploratory.action[:64])
    slopes = {}
    for weight in (0.0, 10.0):
        agent = fit_smoke(
            "oril",
            mixed_data[False],
            tmp_path / str(weight),
            overrides=[f"cost_gradient_penalty={weight}", "cost_updates=1000", "cost_lr=1e-3"],
        )
        points = [obs.clone().requires_grad_(), action.clone().requires_grad_()]
        grads = torch.autograd.grad(agent.learned_cost.net.logits(*points).sum(), points)
        slopes[weight] = sum(g.square().sum(-1) for g in grads).mean().item()
    assert slopes[10.0] < slopes[0.0] / 2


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
        sure = type("Sure", (), {"logits": lambda self, obs, action, s=sureness: (2 * obs[:, 0] - 1) * s})()
        losses.append(agent.cost_loss()(sure, expert, exploratory).item())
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
    c = agent.learned_cost.net(obs, action).detach().double()
    expected = {"minus_cost": -c, "gail": -torch.log(c), "airl": torch.log(1 - c) - torch.log(c)}[form]
    reward = agent.learned_cost.reward({"obs": obs, "action": action, "done": torch.zeros(4)})
    assert torch.allclose(reward.double(), expected, atol=1e-5)
    assert absorbing_reward(0.5, form) == pytest.approx({"minus_cost": -0.5, "gail": np.log(2), "airl": 0.0}[form])
    # the absorbing state is the worst a step can be: no visited pair's reward is below it
    assert absorbing_reward(1.0, form) <= reward.min().item()


def test_reward_scale_multiplies_every_step_s_reward_and_the_absorbing_state_s(mixed_data, tmp_path):
    import torch

    agent = fit_smoke("oril", mixed_data[False], tmp_path)
    batch = {
        "obs": torch.as_tensor(mixed_data[False].exploratory.obs[:4]),
        "action": torch.as_tensor(mixed_data[False].exploratory.action[:4]),
        "done": torch.tensor([0.0, 1.0, 0.0, 1.0]),
    }
    plain = agent.learned_cost.reward(batch)
    agent.config.reward_scale = 0.1
    assert torch.allclose(agent.learned_cost.reward(batch), 0.1 * plain)


@pytest.mark.parametrize("name", ["combo", "cameron"])
def test_bfloat16_learner_trains_and_acts_in_float32(name, mixed_data, tmp_path):
    cls = resolve_agent(name)
    config = make_config(cls.Config, "smoke", ["learner.precision=bfloat16"])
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
        config = dataclasses.replace(make_config(ComboConfig, "smoke").learner, expert_fraction=fraction)
        learner = synthetic_learner(config, data, model, expert_rows=100)
        from_expert = int((learner.sample_real(64)["obs"][:, 0] == 1000.0).sum())
        assert from_expert == expected if expected is not None else from_expert < 16


@pytest.mark.parametrize("share, from_starts", [(0.25, 16), (0.0, 0)])
def test_rollout_start_share_starts_that_share_of_a_rounds_rollouts_at_episode_starts(share, from_starts):
    import dataclasses

    import torch

    from baselines.combo import ComboConfig
    from baselines.dynamics import DynamicsConfig, DynamicsEnsemble
    from baselines.experiments.bench import ACT_DIM, OBS_DIM, synthetic_hopper_data, synthetic_learner

    data = synthetic_hopper_data(rows=1000)
    data.episode_starts = np.full((3, OBS_DIM), 1000.0, np.float32)  # no state of D equals an episode start
    model = DynamicsEnsemble(OBS_DIM, ACT_DIM, DynamicsConfig(members=2, elites=1, hidden=8, layers=1), False)
    smoke = make_config(ComboConfig, "smoke").learner
    config = dataclasses.replace(smoke, rollout_batch=64, rollout_start_share=share)
    uniform, episode_starts = synthetic_learner(config, data, model).rollout_starts()
    assert len(uniform) == 64 - from_starts and len(episode_starts) == from_starts
    assert (episode_starts == 1000.0).all() and not (uniform == 1000.0).all(dim=1).any()
    all_uniform, _ = synthetic_learner(
        dataclasses.replace(config, rollout_start_share=0.0), data, model
    ).rollout_starts()
    assert torch.equal(uniform, all_uniform[: len(uniform)])  # the uniform draws stay as they were


@pytest.mark.parametrize("start_horizon, start_steps", [(7, 7), (0, 2)])
def test_rollouts_from_episode_starts_run_their_own_horizon_and_are_marked(start_horizon, start_steps):
    """Under ``conservative_start_rollouts=False`` the model buffer marks exactly the rows of rollouts from episode
    starts, whether they run their own horizon or share the round's."""
    import dataclasses

    import torch

    from baselines.combo import ComboConfig
    from baselines.dynamics import DynamicsConfig, DynamicsEnsemble
    from baselines.experiments.bench import ACT_DIM, OBS_DIM, synthetic_hopper_data, synthetic_learner

    data = synthetic_hopper_data(rows=1000)
    data.obs[:, 1:] *= 0.01  # healthy Hopper states, so that no rollout terminates
    data.episode_starts = np.full((3, OBS_DIM), 0.5, np.float32)
    data.episode_starts[:, :2] = 1.25, 0.0
    model = DynamicsEnsemble(OBS_DIM, ACT_DIM, DynamicsConfig(members=2, elites=1, hidden=8, layers=1), False)
    model.step = lambda obs, action, generator: (obs, None)  # a model that stands still: no rollout terminates
    smoke = make_config(ComboConfig, "smoke").learner
    config = dataclasses.replace(
        smoke,
        rollout_batch=10,
        rollout_horizon=2,
        rollout_start_share=0.2,
        rollout_start_horizon=start_horizon,
        rollout_retain=1,
        conservative_start_rollouts=False,
    )
    learner = synthetic_learner(config, data, model)
    learner.rollout()
    buffer = learner.model_buffer
    assert buffer.size == buffer.capacity == 8 * 2 + 2 * start_steps
    from_episode_starts = (buffer.data["obs"] == torch.as_tensor(data.episode_starts[0])).all(dim=1)
    assert int(from_episode_starts.sum()) == 2 * start_steps
    assert torch.equal(buffer.data["from_start"], from_episode_starts.float())


@pytest.mark.parametrize("start_rows", [(), (1, 4)])
def test_conservative_term_equals_a_plain_loop_over_states_critics_and_samples(start_rows):
    """The fused, reshaped CQL(H) term against the formula computed one state, critic and action at a time; model
    rows marked as from episode starts (``conservative_start_rollouts=False``) leave the push-down's mean."""
    import math

    import torch

    from baselines.combo import LearnerConfig
    from baselines.dynamics import DynamicsConfig, DynamicsEnsemble
    from baselines.experiments.bench import ACT_DIM, OBS_DIM, synthetic_hopper_data, synthetic_learner

    data = synthetic_hopper_data(rows=200)
    model = DynamicsEnsemble(OBS_DIM, ACT_DIM, DynamicsConfig(members=2, elites=1, hidden=8, layers=1), True)
    config = LearnerConfig(hidden=8, layers=1, batch_size=10, cql_samples=3, rollout_batch=16, beta=2.0)
    learner = synthetic_learner(config, data, model)
    learner._n_real, samples = 4, 3
    batch = {k: torch.as_tensor(getattr(data, k)[:10]) for k in ("obs", "action", "next_obs")}
    if start_rows:
        batch["from_start"] = torch.zeros(10)
        batch["from_start"][[4 + i for i in start_rows]] = 1.0
    kept = [i for i in range(6) if i not in start_rows]
    sac = learner.sac
    q = sac.q_values(batch["obs"], batch["action"])
    state = learner.generator.get_state()
    fused, _ = learner.conservative_term(sac, batch, q)
    learner.generator.set_state(state)
    model_obs, model_next = batch["obs"][4:], batch["next_obs"][4:]
    with torch.no_grad():  # the same draws, in the same order, as the fused term makes them
        uniform = learner.action_low + learner.action_range * torch.rand((18, ACT_DIM), generator=learner.generator)
        pi_now, logp_now = sac.actor.sample(model_obs.repeat_interleave(samples, 0), learner.generator)
        pi_next, logp_next = sac.actor.sample(model_next.repeat_interleave(samples, 0), learner.generator)
    log_uniform = learner.uniform_log_density.item()
    expected = 0.0
    for critic in range(2):
        pushed_up = []
        for i in range(6):
            terms = []
            for j in range(i * samples, (i + 1) * samples):
                for action, log_density in (
                    (uniform[j], log_uniform),
                    (pi_now[j], logp_now[j]),
                    (pi_next[j], logp_next[j]),
                ):
                    value = sac.q_values(model_obs[i : i + 1], action[None])[critic, 0].item()
                    terms.append(value - float(log_density))
            pushed_up.append(math.log(sum(math.exp(t) for t in terms)))
        pushed_down = [
            sac.q_values(batch["obs"][i : i + 1], batch["action"][i : i + 1])[critic, 0].item() for i in range(4)
        ]
        expected += sum(pushed_up[i] for i in kept) / len(kept) - sum(pushed_down) / 4
    assert fused.item() == pytest.approx(2.0 * expected, rel=1e-4)


def test_cameron_fills_its_cost_buffer_in_the_configured_proportions():
    import torch

    from baselines.cameron import CAMERON, CameronConfig
    from offirl_bench.buffer import RingBuffer

    def pairs(marker: float, n: int = 500) -> dict:
        return {"obs": torch.full((n, 2), marker), "action": torch.zeros(n, 1)}

    for shares, expected in (((0.5, 0.25, 0.25), (32, 16, 16)), ((1.0, 1.0, 0.0), (32, 32, 0))):
        overrides = [f"{name}={share}" for name, share in zip(("f_A", "f_B", "f_D"), shares)] + ["cost_samples=64"]
        agent = CAMERON(make_config(CameronConfig, "smoke", overrides), seed=0, device="cpu")
        agent.generator = agent.make_generator()
        agent.cost_buffer = RingBuffer(1000, {"obs": (2,), "action": (1,)})
        agent.exploratory = pairs(3.0)
        agent.fill_cost_buffer(pairs(1.0), pairs(2.0))
        markers = agent.cost_buffer.rows()["obs"][:, 0]
        assert tuple(int((markers == m).sum()) for m in (1.0, 2.0, 3.0)) == expected


def test_cosine_actor_decay_reaches_zero_at_the_runs_end_and_leaves_the_critics_alone():
    from baselines.combo import LearnerConfig
    from baselines.dynamics import DynamicsConfig, DynamicsEnsemble
    from baselines.experiments.bench import ACT_DIM, OBS_DIM, synthetic_hopper_data, synthetic_learner

    data = synthetic_hopper_data(rows=200)
    model = DynamicsEnsemble(OBS_DIM, ACT_DIM, DynamicsConfig(members=2, elites=1, hidden=8, layers=1), True)
    config = LearnerConfig(
        hidden=8, layers=1, batch_size=8, cql_samples=2, rollout_batch=8, actor_lr=1e-4, actor_lr_decay="cosine"
    )
    learner = synthetic_learner(config, data, model, total_updates=4)
    rates = []
    for _ in range(4):
        learner.update(lambda batch: batch["true_reward"])
        rates.append(learner.sac.actor_opt.param_groups[0]["lr"])
    assert rates[0] == pytest.approx(1e-4 * (1 + np.cos(np.pi / 4)) / 2) and rates[-1] == pytest.approx(0, abs=1e-12)
    assert learner.sac.critic_opt.param_groups[0]["lr"] == config.lr


def test_model_estimates_discount_the_agents_reward_up_to_the_models_termination(mixed_data, tmp_path):
    import torch

    agent = fit_smoke("combo", mixed_data[True], tmp_path)
    alive = torch.tensor([[1.0, 1.0], [1.0, 0.0], [1.0, 0.0]])  # (step, start): the second start ends at step 0
    rows = {"true_reward": torch.tensor([[1.0, 2.0], [3.0, 5.0], [4.0, 7.0]]), "alive": alive}
    gamma = agent.config.learner.gamma
    estimates = agent.rollout_estimates(rows)
    assert estimates["model_value"] == pytest.approx(((1 + 3 * gamma + 4 * gamma**2) + 2) / 2)
    assert estimates["model_length"] == 2.0


def test_model_estimates_are_a_fixed_function_of_the_policy(mixed_data, tmp_path):
    import torch

    agent = fit_smoke("oril", mixed_data[False], tmp_path)
    first = agent.curve_estimates()
    assert set(first) == {"model_value", "model_length", "model_cost"}
    assert 1 <= first["model_length"] <= agent.config.model_estimate_horizon and 0 < first["model_cost"] < 1
    assert agent.curve_estimates() == first
    with torch.no_grad():
        agent.learner.policy.trunk[-1].bias += 1.0  # another policy, the same starts and model noise
    assert agent.curve_estimates() != first


def test_the_averaged_policy_trails_the_actor_and_is_what_the_agent_acts_with(mixed_data, tmp_path):
    import torch

    cls = resolve_agent("combo")
    agent = cls(make_config(cls.Config, "smoke", ["learner.policy_average=0.9"]), seed=0, device="cpu")
    agent.fit(mixed_data[True], logger=Logger(tmp_path, quiet=True))
    learner = agent.learner
    assert agent.actor is learner.policy and learner.policy is not learner.sac.actor
    online = torch.cat([p.flatten() for p in learner.sac.actor.parameters()])
    average = torch.cat([p.flatten() for p in learner.policy.parameters()])
    assert not torch.equal(online, average) and (online - average).abs().max() < 0.1


def test_layer_norm_critics_stay_bounded_far_off_the_data():
    """Without it a ReLU critic grows linearly with its input's scale; with it every hidden layer is normalised,
    so each critic stays within its ``output_range`` wherever the input lies."""
    import torch

    from offirl_bench.sac import SAC, SACConfig

    far = 1000.0 * torch.randn(4096, 14, generator=torch.Generator().manual_seed(0))
    values = {}
    for layer_norm in (False, True):
        sac = SAC(11, 3, SACConfig(hidden=16, layers=2, critic_layer_norm=layer_norm))
        sac.reset_parameters(torch.Generator().manual_seed(0))
        values[layer_norm] = sac.critic(far).detach()
    low, high = sac.critic.output_range()
    assert (values[True] >= low[:, None]).all() and (values[True] <= high[:, None]).all()
    assert values[False].abs().max() > high.abs().max()
    with pytest.raises(ValueError, match="bounded"):
        SAC(11, 3, SACConfig(hidden=16, layers=2)).critic.output_range()


def test_a_critic_output_range_is_what_gradient_ascent_on_the_last_hidden_layer_reaches():
    """The range is exact: ascending (and descending) the output over the last hidden layer's normalised vectors
    from many starts reaches its ends and never passes them."""
    import torch

    from offirl_bench.nn import EnsembleMLP

    generator = torch.Generator().manual_seed(0)
    net = EnsembleMLP(2, 3, 1, 8, 1, layer_norm=True)
    with torch.no_grad():
        net.out.weight.copy_(torch.randn(2, 8, 1, generator=generator) * torch.tensor([1.0, 3.0]).view(2, 1, 1))
    low, high = net.output_range()
    x = torch.randn(2, 2048, 8, generator=generator, requires_grad=True)
    optimiser = torch.optim.Adam([x], lr=0.05)
    for sign, end in ((1.0, high), (-1.0, low)):
        for _ in range(400):
            hidden = torch.relu(torch.nn.functional.layer_norm(x, (8,), eps=0.0))
            outputs = torch.baddbmm(net.out.bias, hidden, net.out.weight).squeeze(-1)
            optimiser.zero_grad()
            (-sign * outputs).sum().backward()
            optimiser.step()
        reached = (sign * outputs).max(1).values.detach()
        assert torch.allclose(sign * end.squeeze(1), reached, atol=1e-3)
        assert (sign * outputs <= sign * end + 1e-5).all()


def test_cameron_with_a_composed_idle_trains_one_learner_for_both_discounts(mixed_data, tmp_path):
    """``idle.compose_from`` at ``eta``: both occupancies come from one Idle learner, composed to ``gamma``, and
    ``sample_by=resampling`` draws them from the data."""
    import torch

    cls = resolve_agent("cameron")
    overrides = ["idle.compose_from=0.9", "idle.sample_by=resampling"]
    agent = cls(make_config(cls.Config, "smoke", overrides), seed=0, device="cpu")
    agent.fit(mixed_data[False], logger=Logger(tmp_path, quiet=True))
    idle = agent.idle["gamma"]
    assert list(agent.idle) == ["gamma"] and idle.discount == 0.9
    assert idle.continuation(agent.config.learner.gamma) == pytest.approx(0.9)
    pairs = agent.mu_idle()
    assert len(pairs["obs"]) == agent.config.cost_samples and torch.isfinite(pairs["obs"]).all()


@pytest.mark.parametrize("rollout_every", [0, 10])
def test_cameron_rolls_out_once_per_iteration_or_on_the_learners_schedule(rollout_every, mixed_data, tmp_path):
    """The paper's step 2 (one round per iteration) runs only when the learner has no schedule of its own; the
    smoke budget's 3 iterations of 10 updates then give the same 3 rounds either way, never both."""
    from baselines.combo import ComboLearner

    rounds = []
    cls = resolve_agent("cameron")
    agent = cls(make_config(cls.Config, "smoke", [f"learner.rollout_every={rollout_every}"]), seed=0, device="cpu")
    original = ComboLearner.rollout

    def counted(learner, *args):
        rounds.append(learner.updates)
        original(learner, *args)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ComboLearner, "rollout", counted)
        agent.fit(mixed_data[False], logger=Logger(tmp_path, quiet=True))
    assert rounds == [0, 10, 20]


def sac_after_updates(compiled: bool, updates: int = 3):
    """A small SAC with layer-norm critics after ``updates`` steps on one fixed batch, and its critic losses."""
    import torch

    from offirl_bench.sac import SAC, SACConfig

    generator = torch.Generator().manual_seed(0)
    sac = SAC(11, 3, SACConfig(hidden=16, layers=2, critic_layer_norm=True)).reset_parameters(generator)
    if compiled:
        assert sac.compile_critics(torch.device("cpu"))
    batch = {"obs": torch.randn(32, 11, generator=generator), "action": torch.rand(32, 3, generator=generator)}
    batch.update(next_obs=batch["obs"] + 0.1, reward=torch.randn(32, generator=generator), done=torch.zeros(32))
    losses = [sac.update(batch, generator=generator)["critic_loss"].item() for _ in range(updates)]
    return sac, losses


@pytest.mark.slow
def test_compiled_critics_learn_as_the_eager_ones_do_and_save_the_same_keys():
    """``compile_critics`` changes the order of floating-point sums only: the same losses to 1e-4 relative, and
    a ``state_dict`` an eager SAC loads."""
    eager, eager_losses = sac_after_updates(compiled=False)
    compiled, compiled_losses = sac_after_updates(compiled=True)
    assert compiled_losses == pytest.approx(eager_losses, rel=1e-4)
    assert compiled.state_dict().keys() == eager.state_dict().keys()
    eager.load_state_dict(compiled.state_dict())


def test_critics_run_eagerly_with_one_warning_where_no_compiler_is_there(monkeypatch, capsys):
    import torch

    from offirl_bench import nn as suite_nn
    from offirl_bench.sac import SAC, SACConfig

    monkeypatch.setattr(suite_nn.shutil, "which", lambda name: None)
    sac = SAC(11, 3, SACConfig(hidden=8, layers=1))
    assert not sac.compile_critics(torch.device("cpu"))
    assert capsys.readouterr().err.count("no compiler for cpu") == 1
    assert sac.critic._compiled_call_impl is None


def test_cameron_s_cost_warm_up_tells_the_expert_from_the_exploratory_data_before_the_first_iteration(
    mixed_data, tmp_path
):
    """With no cost updates in the iterations, the warm-up is all the cost learns: without it the cost is the
    untrained network's, about the same on both; with it the expert's pairs are the cheaper."""
    import torch

    data = mixed_data[False]
    pairs = {k: torch.as_tensor(getattr(data, k).obs[:256]) for k in ("expert", "exploratory")}
    actions = {k: torch.as_tensor(getattr(data, k).action[:256]) for k in ("expert", "exploratory")}
    gaps = {}
    for warmup in (0, 300):
        overrides = [f"cost_warmup_updates={warmup}", "cost_updates_per_iteration=0", "cost_lr=1e-3"]
        agent = fit_smoke("cameron", data, tmp_path / str(warmup), overrides=overrides)
        with torch.no_grad():
            cost = {k: agent.learned_cost.net(pairs[k], actions[k]).mean().item() for k in pairs}
        gaps[warmup] = cost["exploratory"] - cost["expert"]
    assert abs(gaps[0]) < 0.05 and gaps[300] > 0.3


def test_centring_pairs_are_every_step_th_pair_of_the_joined_data_and_only_a_centred_cost_chooses_them(
    mixed_data, tmp_path, monkeypatch
):
    """The pairs taken from each part's own rows are those of ``D_E ++ D_b`` at a fixed stride, and a cost
    without ``centre_reward`` neither chooses them nor moves its shift."""
    import numpy as np
    import torch

    from baselines import cost

    data = mixed_data[False]
    monkeypatch.setattr(cost, "CENTRING_ROWS", len(data.all()) // 7)
    pairs = cost.centring_pairs(data, torch.device("cpu"))
    joined = data.all()
    step = int(np.ceil(len(joined) / cost.CENTRING_ROWS))
    assert step > 1 and len(data.expert) % step != 0
    for key in ("obs", "action"):
        assert np.array_equal(pairs[key].numpy(), np.asarray(getattr(joined, key), dtype=np.float32)[::step])
    agent = fit_smoke("oril", data, tmp_path, overrides=["reward_form=airl"])
    assert agent.learned_cost.centring is None and agent.learned_cost.shift == 0.0


@pytest.mark.parametrize("name", ["oril", "cameron"])
def test_a_centred_reward_averages_zero_over_the_data_and_shifts_every_reward_alike(name, mixed_data, tmp_path):
    """``centre_reward`` moves the step rewards and the absorbing state's by one constant, the one that makes
    the step reward's mean over ``D``'s centring pairs 0."""
    import torch

    from baselines.cost import centring_pairs

    data = mixed_data[False]
    agent = fit_smoke(name, data, tmp_path, overrides=["centre_reward=true", "reward_form=airl"])
    cost, pairs = agent.learned_cost, centring_pairs(data, torch.device("cpu"))
    with torch.no_grad():
        centred = cost.step_reward(pairs["obs"], pairs["action"])
        shift, cost.shift = cost.shift, 0.0
        plain = cost.step_reward(pairs["obs"], pairs["action"])
        plain_absorbing = cost.absorbing_step_reward()
        cost.shift = shift
    assert abs(shift) > 1e-3 and centred.mean().item() == pytest.approx(0.0, abs=1e-4)
    assert torch.allclose(centred, plain + shift) and cost.absorbing_step_reward() == pytest.approx(
        plain_absorbing + shift
    )
