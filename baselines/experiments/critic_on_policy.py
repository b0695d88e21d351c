"""Compare a finished run's critic with what its policy really earns, on the task's own evaluation episodes.
Usage: python -m baselines.experiments.critic_on_policy RUN_DIR [--episodes N] [--every K] [--starts N]
       python -m baselines.experiments.critic_on_policy CHECKPOINT --agent NAME --task TASK [--set K=V ...]

``RUN_DIR`` is a finished run's folder (``<out>/<task>/<label>/seed-<n>``) holding ``agent.pt`` and
``checkpoint.pt``. A ``checkpoint.pt`` of a run still going (or a copy of one) is read with the agent, task and
fields it runs with (the standard budget plus ``--set``), so a policy can be probed at a curve point where it falls.
Each episode is played with the deterministic policy in the real environment. At every step it prints the
critics' value ``min(Q1, Q2)(s_t, a_t)`` next to the discounted return the learner's own reward gives from
``t`` on. For a learned-cost agent that reward is its ``reward_form`` of the cost, with the absorbing state's
reward after a termination; for a true-reward agent it is the environment's reward. A truncated episode's
remainder counts 0 (not the critic's value, which is what is being checked). The diagnostic behind the Q finding in
leaderboard/diagnostics/README.md. Layer-normalised critics first print the range their output can reach.
``--starts N`` then sets the policy's action beside the data's own and a uniform one at the first ``N`` episode
starts of ``D``: whether the actor follows its critic where every evaluation episode begins. ``--dataset-pairs N``
sets the critic's value at the policy's action on ``N`` pairs of each of the task's datasets beside the learner's
reward there: whether the critic tells apart the states its reward tells apart.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from baselines.combo import sac_config
from baselines.common import data_dims
from baselines.cost import LearnedCost
from offirl_bench.agents import resolve_agent
from offirl_bench.data import load_offline_data, read_transitions
from offirl_bench.envs import make_env
from offirl_bench.nn import EnsembleMLP
from offirl_bench.runner import task_config
from offirl_bench.sac import SAC
from offirl_bench.tasks import get_task


def load_critic(checkpoint: Path, agent) -> EnsembleMLP:
    """The learner's two critics from a run's checkpoint."""
    sac = torch.load(checkpoint, map_location="cpu", weights_only=True)["agent"]["learner"]["sac"]
    critic = SAC(agent.dims["obs_dim"], agent.dims["act_dim"], sac_config(agent.config.learner)).critic
    critic.load_state_dict({k.removeprefix("critic."): v for k, v in sac.items() if k.startswith("critic.")})
    return critic


@torch.no_grad()
def play_episode(agent, env, seed: int) -> dict:
    """One deterministic episode in the simulator: its states (the last one included), actions, environment rewards
    and whether it terminated."""
    obs, _ = env.reset(seed=seed)
    states, actions, rewards, done, terminated = [obs], [], [], False, False
    while not done:
        action = agent.act(obs[None])[0]
        obs, env_reward, terminated, truncated, _ = env.step(action)
        states.append(obs)
        actions.append(action)
        rewards.append(env_reward)
        done = terminated or truncated
    return {
        "obs": np.array(states, dtype=np.float32),
        "action": np.array(actions, dtype=np.float32),
        "env_reward": np.array(rewards),
        "terminated": terminated,
    }


@torch.no_grad()
def play(agent, critic: EnsembleMLP, env, seed: int) -> dict[str, np.ndarray]:
    """One deterministic episode: per step the critics' value, the learner's reward, and whether it terminated."""
    episode = play_episode(agent, env, seed)
    s, a = torch.as_tensor(episode["obs"][:-1]), torch.as_tensor(episode["action"])
    q = critic(torch.cat([s, a], -1)).squeeze(-1).min(0).values.numpy()
    return {"q": q, "reward": learner_rewards(agent, s, a, episode["env_reward"]), "terminated": episode["terminated"]}


def learner_rewards(agent, s: torch.Tensor, a: torch.Tensor, env_reward: np.ndarray) -> np.ndarray:
    """The rewards the learner trains on for an episode's steps."""
    if not hasattr(agent, "learned_cost"):
        return env_reward.astype(np.float64)
    return agent.learned_cost.step_reward(s, a).numpy().astype(np.float64)


def realised_values(episode: dict, agent) -> np.ndarray:
    """The discounted return of the learner's reward from each step on."""
    gamma = agent.config.learner.gamma
    tail = 0.0
    if episode["terminated"] and hasattr(agent, "learned_cost"):
        tail = agent.learned_cost.absorbing_step_reward() / (1 - gamma)
    values, value = np.zeros(len(episode["q"])), tail
    for t in reversed(range(len(values))):
        value = episode["reward"][t] + gamma * value
        values[t] = value
    return values


def print_output_range(critic: EnsembleMLP) -> None:
    """The least and greatest value each layer-normalised critic can give anywhere, and the ceiling of
    ``min(Q1, Q2)``: a Q that sits at its ceiling along an episode cannot order those states."""
    low, high = (bound.squeeze(1).tolist() for bound in critic.output_range())
    ranges = ", ".join(f"Q{i + 1} [{lo:.1f}, {hi:.1f}]" for i, (lo, hi) in enumerate(zip(low, high)))
    print(f"critics' output range: {ranges}; min(Q1, Q2) is at most {min(high):.1f}")


def agent_from_checkpoint(
    checkpoint: Path, agent_name: str, task, overrides: list[str], budget: str = "standard", data=None
):
    """The acting policy (and learned cost) of a model-based agent's checkpoint, at ``budget`` plus ``overrides``;
    prints the update count it was saved at. ``data`` is the task's offline data, read here when not given."""
    cls = resolve_agent(agent_name)
    agent = cls(task_config(cls, task, budget, overrides), seed=0, device="cpu")
    data = load_offline_data(task) if data is None else data
    agent.dims, generator = data_dims(data), agent.make_generator()
    agent.build(agent.dims, generator)
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)["agent"]
    agent.actor.load_state_dict(state["learner"]["policy"])
    if "cost" in state:
        agent.learned_cost = LearnedCost(agent.dims, agent.config, generator)
        agent.learned_cost.load_state_dict(state["cost"])
        agent.learned_cost.centre(data)
    print(f"{checkpoint}: saved at {state['learner']['updates']} learner updates")
    return agent


@torch.no_grad()
def start_action_values(agent, critic: EnsembleMLP, data, n: int) -> str:
    """``min(Q1, Q2)`` at the first ``n`` episode starts of ``D`` for the data's action, the policy's and a uniform
    one (means), and the share of the starts where the policy's action is valued above the data's."""
    everything = data.all()
    first = np.flatnonzero(everything.timestep == 0)[:n]
    s = torch.as_tensor(everything.obs[first], dtype=torch.float32)
    low, high = (torch.as_tensor(b, dtype=torch.float32) for b in (data.action_low, data.action_high))
    uniform = low + (high - low) * torch.rand((len(s), len(low)), generator=torch.Generator().manual_seed(0))
    actions = {
        "data": torch.as_tensor(everything.action[first], dtype=torch.float32),
        "policy": torch.as_tensor(agent.act(everything.obs[first]), dtype=torch.float32),
        "uniform": uniform,
    }
    q = {k: critic(torch.cat([s, a], -1)).squeeze(-1).min(0).values for k, a in actions.items()}
    means = ", ".join(f"{k} {v.mean().item():.1f}" for k, v in q.items())
    ahead = (q["policy"] > q["data"]).float().mean().item()
    return f"at {len(s)} episode starts of D: Q of the action of {means}; the policy's above the data's at {ahead:.0%}"


@torch.no_grad()
def dataset_action_values(agent, critic: EnsembleMLP, dataset_id: str, n: int) -> str:
    """``min(Q1, Q2)`` on ``n`` pairs of a dataset (drawn with seed 0): at the policy's action (mean, and spread
    over the states), at the data's action, and at 16 uniform actions (mean, and spread over them per state); and
    the learner's mean reward at the data's pairs, for a learned-cost agent."""
    rows = read_transitions(dataset_id)
    idx = np.random.default_rng(0).choice(len(rows.obs), n)
    s, data_action = (torch.as_tensor(getattr(rows, k)[idx], dtype=torch.float32) for k in ("obs", "action"))

    def q(action: torch.Tensor) -> torch.Tensor:
        return critic(torch.cat([s, action], -1)).squeeze(-1).min(0).values

    policy = q(torch.as_tensor(agent.act(rows.obs[idx]), dtype=torch.float32))
    generator = torch.Generator().manual_seed(0)
    uniform = torch.stack([q(torch.rand(data_action.shape, generator=generator) * 2 - 1) for _ in range(16)])
    line = (
        f"{dataset_id}: Q of the policy's action {policy.mean():.1f} (spread over states {policy.std():.2f}), "
        f"the data's {q(data_action).mean():.1f}, uniform {uniform.mean():.1f} (spread {uniform.std(0).mean():.2f})"
    )
    if hasattr(agent, "learned_cost"):
        line += f"; reward {agent.learned_cost.step_reward(s, data_action).mean():.2f}"
    return line


def main(
    path: Path,
    episodes: int,
    every: int,
    agent_name: str | None,
    task_id: str | None,
    overrides,
    starts: int = 0,
    dataset_pairs: int = 0,
) -> None:
    """Print Q against the realised value along ``episodes`` of the task's protocol."""
    torch.set_num_threads(1)
    if agent_name is None:
        record = json.loads(path.with_suffix(".json").read_text())
        task, data = get_task(record["task"]), None
        agent, checkpoint = resolve_agent(record["agent"]).load(path / "agent.pt"), path / "checkpoint.pt"
    else:
        task, checkpoint = get_task(task_id), path
        data = load_offline_data(task)
        agent = agent_from_checkpoint(checkpoint, agent_name, task, overrides, data=data)
    critic = load_critic(checkpoint, agent)
    if critic.layer_norm:
        print_output_range(critic)
    env = make_env(task.env_id, **task.env_kwargs)
    for seed in task.protocol.seeds()[:episodes]:
        episode = play(agent, critic, env, seed)
        values = realised_values(episode, agent)
        n = len(values)
        print(f"episode seed {seed}: {n} steps, {'terminated' if episode['terminated'] else 'truncated'}")
        for t in sorted({*range(0, n, every), n - 1}):
            q, reward = episode["q"][t], episode["reward"][t]
            print(f"  t={t:4d}  Q={q:9.2f}  realised={values[t]:9.2f}  reward={reward:7.3f}")
    if starts:
        print(start_action_values(agent, critic, load_offline_data(task) if data is None else data, starts))
    for dataset_id in task.datasets if dataset_pairs else ():
        print(dataset_action_values(agent, critic, dataset_id, dataset_pairs))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", type=Path, help="a finished run's folder, or a checkpoint with --agent and --task")
    parser.add_argument("--agent", help="the agent of a checkpoint")
    parser.add_argument("--task", help="the task of a checkpoint")
    parser.add_argument("--set", nargs="+", default=[], dest="overrides", help="fields the checkpoint's run set")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--every", type=int, default=10, help="print every K-th step (and the last)")
    parser.add_argument("--starts", type=int, default=0, help="compare actions at the first N episode starts of D")
    parser.add_argument("--dataset-pairs", type=int, default=0, help="Q and reward on N pairs of each dataset")
    args = parser.parse_args()
    if (args.agent is None) != (args.task is None):
        parser.error("a checkpoint needs both --agent and --task")
    main(args.path, args.episodes, args.every, args.agent, args.task, args.overrides, args.starts, args.dataset_pairs)
