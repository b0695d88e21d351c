"""Where the learned model ends a policy's episodes: the model against the simulator along the policy's own play.
Usage: python -m baselines.experiments.model_on_policy CHECKPOINT --agent NAME --task TASK --seed N
       [--budget NAME] [--set K=V ...]

A run's curve points carry ``model_length``, the steps the policy survives in the learned model from episode starts
of ``D``. Where it is far below the simulator's episode length, the model ends episodes the simulator does not, and
this separates the two ways it can: one step's error, and error that compounds along a rollout. Each evaluation
episode is played with the deterministic policy in the real environment. Along it, it prints:

- ``one-step``: the share of the real steps ``(s_t, a_t)`` whose next state the model calls terminal where the
  simulator does not, with the elites' mean prediction and with the sampled steps the learner rolls out with (a
  random elite and a draw of its Gaussian, ``--draws`` per step), and which health check those draws fail;
- ``rollout``: the steps the policy survives in the model from the episode's own start state, with the mean
  prediction and with sampled steps (``--draws`` rollouts), and the check that ends the sampled ones;
- ``one-step error``: the mean absolute error of the elites' mean prediction on the episode's first 20 steps and on
  its steps from 100 on;
- ``drift``: the mean absolute distance from the simulator's state after 5, 10, 15 and 20 steps of the mean
  prediction, closed-loop (the policy acts on the model's states) and open-loop (the episode's own actions).

The ensemble is the run's own, read from the dynamics cache (the run's data, ``--seed``, ``--budget`` and fields;
trained again where the cache has none), and the checkpoint's policy is read as
:mod:`baselines.experiments.critic_on_policy` reads it. The diagnostic behind the model finding of
``rollout-start-share/`` in leaderboard/diagnostics/README.md.
"""

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from baselines.dynamics import cached_dynamics
from baselines.experiments.critic_on_policy import agent_from_checkpoint, play_episode
from baselines.termination import hopper_failed_checks, termination_fn
from offirl_bench.data import load_offline_data
from offirl_bench.envs import make_env
from offirl_bench.tasks import env_family, get_task


def hopper_failed_check(next_obs: torch.Tensor) -> list[str]:
    """Per row, the first Hopper-v5 health check ``next_obs`` fails (``height``, ``angle``, ``range``) or ``""``."""
    checks = hopper_failed_checks(next_obs)
    return [next((name for name, failed in checks.items() if failed[i]), "") for i in range(len(next_obs))]


@torch.no_grad()
def one_step(model, terminated, episode: dict, draws: int, generator: torch.Generator) -> dict:
    """The model's false terminations on the episode's real steps that the simulator continues from."""
    live = len(episode["action"]) - int(episode["terminated"])
    obs = torch.as_tensor(episode["obs"][:live])
    action = torch.as_tensor(episode["action"][:live])
    mean_done = terminated(model.mean_step(obs, action)).float().mean().item()
    sampled = [model.step(obs, action, generator)[0] for _ in range(draws)]
    sampled_done = torch.stack([terminated(s) for s in sampled]).float()
    checks = Counter(c for s in sampled for c in hopper_failed_check(s) if c)
    return {"mean": mean_done, "sampled": sampled_done.mean().item(), "checks": checks, "steps": live}


@torch.no_grad()
def rollout_lengths(model, terminated, policy, start: np.ndarray, horizon: int, draws: int, generator) -> dict:
    """Steps survived in the model from ``start`` under the deterministic policy: mean prediction, and ``draws``
    sampled rollouts with the check that ended each."""
    obs = torch.as_tensor(start).unsqueeze(0)
    mean_length = horizon
    for t in range(horizon):
        obs = model.mean_step(obs, policy.deterministic(obs))
        if terminated(obs).item():
            mean_length = t + 1
            break
    obs, alive = obs.new_tensor(start).expand(draws, -1).clone(), torch.ones(draws, dtype=torch.bool)
    lengths, ended_by = torch.full((draws,), horizon), Counter()
    for t in range(horizon):
        next_obs = model.step(obs, policy.deterministic(obs), generator)[0]
        ending = alive & terminated(next_obs)
        lengths[ending] = t + 1
        ended_by.update(c for c, e in zip(hopper_failed_check(next_obs), ending) if e)
        alive &= ~ending
        if not alive.any():
            break
        obs = torch.where(alive[:, None], next_obs, obs)
    return {"mean": mean_length, "sampled": lengths.float().numpy(), "ended_by": ended_by}


@torch.no_grad()
def one_step_error(model, episode: dict) -> tuple[float, float]:
    """Mean absolute error of the mean prediction on the episode's first 20 steps, and on its steps from 100 on."""
    obs, action = torch.as_tensor(episode["obs"]), torch.as_tensor(episode["action"])
    error = (model.mean_step(obs[:-1], action) - obs[1:]).abs().mean(-1)
    return error[:20].mean().item(), error[100:].mean().item()


@torch.no_grad()
def drift(model, policy, episode: dict, at: tuple[int, ...] = (5, 10, 15, 20)) -> dict[str, list[float]]:
    """Mean absolute distance from the simulator's state after each of ``at`` steps of the mean prediction from the
    episode's start: ``closed`` with the policy acting on the model's states, ``open`` with the episode's actions."""
    real, actions = torch.as_tensor(episode["obs"]), torch.as_tensor(episode["action"])
    closed = opened = real[:1]
    distances = {"closed": [], "open": []}
    for t in range(min(max(at), len(actions))):
        closed = model.mean_step(closed, policy.deterministic(closed))
        opened = model.mean_step(opened, actions[t : t + 1])
        if t + 1 in at:
            distances["closed"].append((closed - real[t + 1]).abs().mean().item())
            distances["open"].append((opened - real[t + 1]).abs().mean().item())
    return distances


def main(
    checkpoint: Path,
    agent_name: str,
    task_id: str,
    seed: int,
    overrides,
    episodes: int,
    draws: int,
    budget: str = "standard",
) -> None:
    """Print the model's terminations against the simulator's along ``episodes`` of the task's protocol."""
    torch.set_num_threads(1)
    task = get_task(task_id)
    if env_family(task.env_id) != "Hopper":
        raise SystemExit("model_on_policy: only Hopper tasks have health checks to name")
    agent = agent_from_checkpoint(checkpoint, agent_name, task, overrides, budget)
    data = load_offline_data(task, with_rewards=agent.uses_true_reward).all()
    model, report = cached_dynamics(
        data, task.env_id, agent.config.dynamics, agent.uses_true_reward, seed, torch.device("cpu")
    )
    print(f"ensemble: {'from the cache' if report['cached'] else 'trained now (no cached one matched)'}")
    terminated, env = termination_fn(task.env_id), make_env(task.env_id, **task.env_kwargs)
    generator = torch.Generator().manual_seed(seed)
    for episode_seed in task.protocol.seeds()[:episodes]:
        print(
            probe_episode(
                model, terminated, agent, play_episode(agent, env, episode_seed), episode_seed, draws, generator
            )
        )


def probe_episode(model, terminated, agent, episode: dict, episode_seed: int, draws: int, generator) -> str:
    """The probe's lines for one simulator episode."""
    horizon = agent.config.model_estimate_horizon
    steps = one_step(model, terminated, episode, draws, generator)
    rollout = rollout_lengths(model, terminated, agent.actor, episode["obs"][0], horizon, draws, generator)
    sampled, (early, late) = rollout["sampled"], one_step_error(model, episode)
    distances = drift(model, agent.actor, episode)
    return (
        f"episode seed {episode_seed}: {len(episode['action'])} steps in the simulator "
        f"({'terminated' if episode['terminated'] else 'truncated'})\n"
        f"  one-step false terminations over its {steps['steps']} live steps: mean prediction "
        f"{steps['mean']:.4f}, sampled {steps['sampled']:.4f} (checks failed: {dict(steps['checks'])})\n"
        f"  rollout from its start (horizon {horizon}): mean prediction {rollout['mean']} steps; sampled "
        f"median {np.median(sampled):.0f}, range {sampled.min():.0f}-{sampled.max():.0f} "
        f"(ended by: {dict(rollout['ended_by'])})\n"
        f"  one-step error: first 20 steps {early:.4f}, steps from 100 on {late:.4f}\n"
        f"  drift after 5, 10, 15, 20 steps: closed-loop {fmt(distances['closed'])}; "
        f"open-loop {fmt(distances['open'])}"
    )


def fmt(values: list[float]) -> str:
    """Values to three decimals."""
    return ", ".join(f"{v:.3f}" for v in values)


def checkpoint_parser(description: str) -> argparse.ArgumentParser:
    """The command line of a probe that plays a run checkpoint's policy against the run's own ensemble."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("checkpoint", type=Path, help="a run's checkpoint.pt")
    parser.add_argument("--agent", required=True, help="the agent of the checkpoint")
    parser.add_argument("--task", required=True, help="the task of the checkpoint")
    parser.add_argument("--seed", type=int, required=True, help="the run's seed (its ensemble's)")
    parser.add_argument("--budget", default="standard", help="the budget the checkpoint's run used")
    parser.add_argument("--set", nargs="+", default=[], dest="overrides", help="fields the checkpoint's run set")
    parser.add_argument("--episodes", type=int, default=3, help="protocol episodes to play")
    return parser


if __name__ == "__main__":
    parser = checkpoint_parser(__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=20, help="sampled model steps per real step, and rollouts")
    args = parser.parse_args()
    main(args.checkpoint, args.agent, args.task, args.seed, args.overrides, args.episodes, args.draws, args.budget)
