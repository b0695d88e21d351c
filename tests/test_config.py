"""Budgets and type-checked overrides."""

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import pytest

from offirl_bench.config import added_defaults, config_identity, field_docs, make_config
from offirl_bench.errors import UserError


@dataclass
class ToyConfig:
    """A config for the tests."""

    steps: int = 10
    """How many steps."""
    rate: float = 0.5
    """A rate."""
    flag: bool = False
    """A switch."""
    name: str = "x"
    """A name."""
    limit: int | None = None
    """An optional limit."""
    mode: Literal["fast", "exact"] = "exact"
    """One of a few words."""

    BUDGETS: ClassVar[dict] = {"smoke": {"steps": 1}, "standard": {}, "paper": {"steps": 100}}


def test_budget_then_overrides():
    config = make_config(ToyConfig, "smoke", ["rate=0.25", "flag=true", "name=y", "limit=3", "mode=fast"])
    assert config == ToyConfig(steps=1, rate=0.25, flag=True, name="y", limit=3, mode="fast")
    assert make_config(ToyConfig, "standard", ["limit=none"]).limit is None


@pytest.mark.parametrize(
    "override, message",
    [
        ("step=3", "did you mean steps"),
        ("steps=3.5", "expected int"),
        ("flag=maybe", "expected bool"),
        ("mode=quick", "choose from fast, exact"),
        ("steps", "key=value"),
    ],
)
def test_bad_overrides_are_user_errors(override, message):
    with pytest.raises(UserError, match=message):
        make_config(ToyConfig, "standard", [override])


def test_unknown_budget():
    with pytest.raises(UserError, match="unknown budget"):
        make_config(ToyConfig, "huge")


def test_identity_is_what_differs_from_the_budget():
    config = make_config(ToyConfig, "paper", ["rate=0.1"])
    assert config_identity(config, "paper") == {"rate": 0.1}
    assert config_identity(make_config(ToyConfig, "paper"), "paper") == {}


@dataclass
class ToyEnvConfig(ToyConfig):
    """A config whose standard budget sets a field on one environment family only."""

    ENV_BUDGETS: ClassVar[dict] = {"standard": {"Ant": {"rate": 0.9}}}


def test_a_budget_s_environment_values_apply_on_that_environment_only_and_under_overrides():
    assert make_config(ToyEnvConfig, "standard", env="Ant").rate == 0.9
    assert make_config(ToyEnvConfig, "standard", env="Hopper").rate == 0.5
    assert make_config(ToyEnvConfig, "standard").rate == 0.5
    assert make_config(ToyEnvConfig, "paper", env="Ant").rate == 0.5, "only the budget that names them"
    assert make_config(ToyEnvConfig, "standard", ["rate=0.1"], env="Ant").rate == 0.1


def test_identity_on_an_environment_is_what_differs_from_the_budget_there():
    on_ant = make_config(ToyEnvConfig, "standard", env="Ant")
    assert config_identity(on_ant, "standard", "Ant") == {}
    assert config_identity(on_ant, "standard", "Hopper") == {"rate": 0.9}
    plain = make_config(ToyEnvConfig, "standard", ["rate=0.5"], env="Ant")
    assert config_identity(plain, "standard", "Ant") == {"rate": 0.5}


@dataclass
class ToyInnerConfig:
    """A nested config with a field added after runs were made."""

    width: int = 4
    """A width."""
    form: str = "old"
    """A field added later, whose default is the code before it."""

    ADDED_DEFAULTS: ClassVar[dict] = {"form": "old"}


@dataclass
class ToyNestedConfig:
    """A config with a nested one."""

    top: int = 1
    """A field added later at the top."""
    inner: ToyInnerConfig = field(default_factory=ToyInnerConfig)
    """The nested config."""

    ADDED_DEFAULTS: ClassVar[dict] = {"top": 1}


def test_added_defaults_are_gathered_by_dotted_name_from_nested_configs():
    from baselines.combo import ComboConfig

    assert added_defaults(ToyNestedConfig) == {"top": 1, "inner.form": "old"}
    assert added_defaults(ComboConfig)["dynamics.bounds_weight"] == "constant"


def test_field_docs_are_read_from_the_source():
    assert field_docs(ToyConfig)["rate"] == "A rate."


def test_run_labels_name_budget_and_changed_fields():
    from offirl_bench.results import run_label

    assert run_label("cameron", "standard", {}) == "cameron"
    assert run_label("cameron", "standard", {"f_D": 0.0}) == "cameron+f_D=0"
    assert run_label("bc", "smoke", {"updates": 10, "lr": 0.5}) == "bc@smoke+lr=0.5+updates=10"


@pytest.mark.parametrize("agent", ["bc", "combo", "oril", "tgr", "cameron"])
@pytest.mark.parametrize(
    "override, message",
    [
        ("{learner}lr=inf", "finite"),
        ("{learner}lr=nan", "finite"),
        ("updates=-1", "must be >= 0"),
        ("{learner}batch_size=0", "must be >= 1"),
        ("{learner}hidden=0", "must be >= 1"),
        ("log_every=0", "must be >= 1"),
    ],
)
def test_every_reference_config_checks_its_ranges_before_any_work(agent, override, message):
    """BC's network fields are its own; the model-based agents' are their learner's (``learner.lr``)."""
    from offirl_bench.agents import resolve_agent

    with pytest.raises(UserError, match=message):
        key = override.format(learner="" if agent == "bc" else "learner.")
        make_config(resolve_agent(agent).Config, "standard", [key])


@pytest.mark.parametrize(
    "agent, override, message",
    [
        ("combo", "learner.gamma=2", r"in \[0, 1\)"),
        ("combo", "learner.beta=nan", "finite"),
        ("combo", "learner.real_fraction=1.5", r"in \[0, 1\]"),
        ("combo", "lr=0.1", "did you mean learner.lr or dynamics.lr"),
        ("combo", "dynamics.max_epochs=0", ">= 1"),
        ("cameron", "idle.lr=-1", "> 0"),
        ("cameron", "idle.conditon=state", "did you mean idle.condition"),
        ("oril", "phi=-0.1", r"in \[0, 1\]"),
        ("cameron", "eta=1", r"in \[0, 1\)"),
    ],
)
def test_model_based_ranges(agent, override, message):
    from offirl_bench.agents import resolve_agent

    with pytest.raises(UserError, match=message):
        make_config(resolve_agent(agent).Config, "standard", [override])


def test_every_budget_of_every_reference_agent_is_within_its_ranges():
    from offirl_bench.agents import registered_agents, resolve_agent

    for name in registered_agents():
        for budget in ("smoke", "standard", "paper"):
            make_config(resolve_agent(name).Config, budget)


def test_bookkeeping_fields_do_not_make_a_row():
    from offirl_bench.agents import resolve_agent

    overrides = ["log_every=7", "eval_every=3", "learner.lr=0.01"]
    config = make_config(resolve_agent("combo").Config, "standard", overrides)
    assert config_identity(config, "standard") == {"learner.lr": 0.01}


def test_only_combo_rolls_out_from_the_episode_starts_in_the_standard_budget():
    from offirl_bench.agents import resolve_agent

    combo = make_config(resolve_agent("combo").Config, "standard").learner
    assert combo.rollout_start_share == 0.1 and combo.rollout_start_horizon == 50
    assert not combo.conservative_start_rollouts
    for agent in ("oril", "tgr", "cameron"):
        learner = make_config(resolve_agent(agent).Config, "standard").learner
        assert learner.rollout_start_share == 0.0 and learner.conservative_start_rollouts


def test_oril_and_tgr_alone_decay_the_actor_s_learning_rate_in_the_standard_budget(tmp_path):
    from offirl_bench.agents import resolve_agent
    from offirl_bench.runner import RunRequest, plan

    for agent in ("oril", "tgr"):
        standard = plan(RunRequest(agent=agent, task="hopper-mixed", out_dir=tmp_path))
        assert standard.config.learner.actor_lr_decay == "cosine" and standard.label == agent
        request = RunRequest(
            agent=agent, task="hopper-mixed", overrides=["learner.actor_lr_decay=constant"], out_dir=tmp_path
        )
        assert plan(request).label == f"{agent}+learner.actor_lr_decay=constant"
        assert make_config(resolve_agent(agent).Config, "paper").learner.actor_lr_decay == "constant"
    for agent in ("combo", "cameron"):
        assert make_config(resolve_agent(agent).Config, "standard").learner.actor_lr_decay == "constant"


def test_the_model_based_standard_runs_on_ant_use_beta_nll_under_their_plain_row_names(tmp_path):
    from offirl_bench.runner import RunRequest, plan

    on_ant = plan(RunRequest(agent="combo", task="ant-mixed", out_dir=tmp_path))
    assert on_ant.config.dynamics.nll_beta == 0.5 and on_ant.label == "combo"
    on_hopper = plan(RunRequest(agent="combo", task="hopper-medium", out_dir=tmp_path))
    assert on_hopper.config.dynamics.nll_beta == 0.0 and on_hopper.label == "combo"
    plain_on_ant = plan(
        RunRequest(agent="combo", task="ant-mixed", overrides=["dynamics.nll_beta=0"], out_dir=tmp_path)
    )
    assert plain_on_ant.label == "combo+dynamics.nll_beta=0"
    cameron_on_ant = plan(RunRequest(agent="cameron", task="ant-mixed", out_dir=tmp_path))
    assert cameron_on_ant.config.dynamics.nll_beta == 0.5 and cameron_on_ant.label == "cameron"
    cameron_on_cheetah = plan(RunRequest(agent="cameron", task="halfcheetah-mixed", out_dir=tmp_path))
    assert cameron_on_cheetah.config.dynamics.nll_beta == 0.0 and cameron_on_cheetah.label == "cameron"


def test_cameron_s_standard_runs_on_halfcheetah_warm_train_and_centre_the_logit_cost_and_hopper_keeps_the_paper_s(
    tmp_path,
):
    from offirl_bench.runner import RunRequest, plan

    on_cheetah = plan(RunRequest(agent="cameron", task="halfcheetah-mixed", out_dir=tmp_path))
    cost = on_cheetah.config
    assert (cost.cost_warmup_updates, cost.cost_updates_per_iteration) == (10_000, 125)
    assert cost.reward_form == "airl" and cost.centre_reward and on_cheetah.label == "cameron"
    assert on_cheetah.config.dynamics.nll_beta == 0.0
    on_ant = plan(RunRequest(agent="cameron", task="ant-mixed", out_dir=tmp_path)).config
    on_hopper = plan(RunRequest(agent="cameron", task="hopper-mixed", out_dir=tmp_path)).config
    for paper_cost in (on_ant, on_hopper):
        assert (paper_cost.cost_warmup_updates, paper_cost.cost_updates_per_iteration) == (0, 25)
        assert paper_cost.reward_form == "minus_cost" and not paper_cost.centre_reward
    paper_cost = plan(
        RunRequest(agent="cameron", task="halfcheetah-mixed", overrides=["centre_reward=false"], out_dir=tmp_path)
    )
    assert paper_cost.label == "cameron+centre_reward=False"
