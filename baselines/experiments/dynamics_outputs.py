"""Which outputs a cached dynamics ensemble fits, and which ones its training loss spends itself on.
Usage: python -m baselines.experiments.dynamics_outputs --agent combo --task ant-mixed --seed 0
       [--budget NAME] [--set K=V ...] [--mse-baseline N] [--train]

On a sample of ``D``'s rows, for each group of outputs (the observed positions, the velocities, Ant's contact
forces, the reward): the elites' squared error against the group's variance, their predicted log-variance, and
the group's share of the Gaussian NLL's variance-weighted error ``(mean - target)^2 / var``, the part of the loss
that moves the means. With a reward head it also sets the true reward beside the predicted one by the actions'
mean magnitude, where the environment's control cost grows, and how often one step ends the episode by the
task's termination rule (in the data, at the mean prediction, at the sampled step of the learner's rollouts).
It reads the agent's ensemble from the dynamics cache; ``--train`` first trains and caches it where it is missing
(the ensemble the agent's run with the same seed and fields would train, and then use).
``--mse-baseline N`` also trains, for N updates, one plain network of a member's size on the same standardised
inputs by mean squared error on standardised targets, and prints its error over variance by group on the same
rows: what the data let a network learn, apart from how the NLL weighs the outputs. The diagnostic behind the Ant
finding of COMBO in leaderboard/diagnostics/README.md ("ant-mixed").
"""

import argparse
import types

import numpy as np
import torch

from baselines.dynamics import (
    DynamicsEnsemble,
    cache_path,
    ensemble_targets,
    read_cached_dynamics,
    train_and_cache_dynamics,
)
from baselines.mujoco_state import DROPPED_POSITIONS
from baselines.termination import termination_fn
from offirl_bench.agents import resolve_agent, uses_true_reward
from offirl_bench.data import load_offline_data
from offirl_bench.envs import make_env
from offirl_bench.nn import descend, init_parameters, mlp
from offirl_bench.runner import task_config
from offirl_bench.tasks import env_family, get_task
from offirl_bench.threads import ProgressBar

DATA_ROWS = 5000
CPU = torch.device("cpu")
ACTION_BINS = (0.0, 0.3, 0.5, 0.7, 0.8, 0.9, 1.0)


def output_groups(env_id: str, obs_dim: int, with_reward: bool) -> dict[str, slice]:
    """The ensemble's outputs by what they predict: the observed positions' and velocities' changes, the rest of
    the observation (Ant-v5's contact forces), and the reward."""
    model = make_env(env_id).unwrapped.model
    positions = model.nq - DROPPED_POSITIONS[env_family(env_id)]
    groups = {"positions": slice(0, positions), "velocities": slice(positions, positions + model.nv)}
    if positions + model.nv < obs_dim:
        groups["contact forces"] = slice(positions + model.nv, obs_dim)
    if with_reward:
        groups["reward"] = slice(obs_dim, obs_dim + 1)
    return groups


def group_table(model: DynamicsEnsemble, obs, action, target: np.ndarray, groups: dict[str, slice]) -> list[str]:
    """One line per group: squared error over variance, mean predicted log-variance, share of the weighted error."""
    with torch.no_grad():
        mean, logvar = model(torch.as_tensor(obs), torch.as_tensor(action))
    elites = model.elite_index
    squared_rows = (mean[elites] - torch.as_tensor(target)) ** 2
    squared = squared_rows.mean(1).numpy()  # (elites, outputs)
    weighted = (squared_rows * torch.exp(-logvar[elites])).mean((0, 1)).numpy()
    variance = target.var(0)
    lines = []
    for name, where in groups.items():
        relative = squared.mean(0)[where] / np.maximum(variance[where], 1e-8)
        lines.append(
            f"{name:>15} ({where.stop - where.start} outputs): error / variance {np.median(relative):.3f} (median), "
            f"log-variance {logvar[elites][..., where].mean():.2f}, "
            f"share of the weighted error {weighted[where].sum() / weighted.sum():.3f}"
        )
    return lines


def termination_line(model: DynamicsEnsemble, obs, action, next_obs, terminated, seed: int) -> str:
    """How often one step from these rows ends the episode by the task's termination rule: in the data, at the
    elites' mean prediction, and at the sampled step the learner's model rollouts take (a random elite and a draw
    of its Gaussian); and the sampled step's spread of the first output (Hopper's and Ant's torso height, which
    the rule reads) against the data's own spread of that change. It separates a model whose mean leaves the
    healthy range from one whose noise does."""
    obs, action = torch.as_tensor(obs), torch.as_tensor(action)
    generator = torch.Generator().manual_seed(seed)
    sampled, _ = model.step(obs, action, generator)
    with torch.no_grad():
        _, logvar = model(obs, action)
    noise = (0.5 * logvar[model.elite_index, :, 0]).exp().mean()
    change = next_obs[:, 0] - obs.numpy()[:, 0]
    steps = (torch.as_tensor(next_obs), model.mean_step(obs, action), sampled)
    fractions = [terminated(step).float().mean() for step in steps]
    return (
        f"termination after one step: data {fractions[0]:.4f}, mean prediction {fractions[1]:.4f}, sampled step "
        f"{fractions[2]:.4f}; first output's predicted noise (std) {noise:.4f}, data's change std {change.std():.4f}"
    )


def mse_baseline(data, targets: np.ndarray, config, rows: np.ndarray, groups: dict, updates: int, seed: int) -> str:
    """Median error over variance by group on ``rows`` of one MLP of a member's size (``config``: the ensemble's),
    trained on ``D`` (``targets``: its :func:`ensemble_targets`) by mean squared error on standardised targets."""
    generator = torch.Generator().manual_seed(seed)
    inputs = torch.as_tensor(np.concatenate([data.obs, data.action], 1))
    target = torch.as_tensor(targets, dtype=torch.float32)
    inputs = (inputs - inputs.mean(0)) / inputs.std(0).clamp_min(1e-6)
    target = (target - target.mean(0)) / target.std(0).clamp_min(1e-6)
    net = init_parameters(mlp(inputs.shape[1], target.shape[1], config.hidden, config.layers, torch.nn.SiLU), generator)
    optimiser = torch.optim.Adam(net.parameters(), config.lr)
    for _ in range(updates):
        batch = torch.randint(len(inputs), (config.batch_size,), generator=generator)
        descend(optimiser, ((net(inputs[batch]) - target[batch]) ** 2).mean())
    with torch.no_grad():
        picked = torch.as_tensor(rows)
        relative = ((net(inputs[picked]) - target[picked]) ** 2).mean(0).numpy() / np.maximum(
            target[picked].var(0).numpy(), 1e-8
        )
    medians = ", ".join(f"{name} {np.median(relative[where]):.3f}" for name, where in groups.items())
    return f"a plain network, {updates} updates by mean squared error: error / variance (median) {medians}"


def reward_by_action_size(model: DynamicsEnsemble, data, rng: np.random.Generator) -> list[str]:
    """The true and predicted reward per step on up to ``DATA_ROWS`` rows of each bin of ``D``'s rows by the mean
    magnitude of their action (the extreme bins are rare in ``D``)."""
    size = np.abs(data.action).mean(1)
    lines = []
    for low, high in zip(ACTION_BINS[:-1], ACTION_BINS[1:]):
        in_bin = np.flatnonzero((size >= low) & ((size < high) | (high == ACTION_BINS[-1])))
        if len(in_bin):
            rows = rng.permutation(in_bin)[:DATA_ROWS]
            predicted = model.mean_reward(torch.as_tensor(data.obs[rows]), torch.as_tensor(data.action[rows]))
            lines.append(
                f"mean |a| {low:.1f}-{high:.1f} ({len(in_bin)} rows of D): true reward {data.reward[rows].mean():.2f}, "
                f"the model's {predicted.mean():.2f}"
            )
    return lines


def agent_ensemble(data, env_id: str, config, with_reward: bool, seed: int, train: bool):
    """The cached ensemble and its report for (data, config, seed); where it is missing, trained and cached if
    ``train``, else a one-line exit."""
    path = cache_path(data, env_id, config, with_reward, seed)
    cached = read_cached_dynamics(path, data, config, with_reward, CPU)
    if cached is not None:
        return cached
    if not train:
        raise SystemExit(f"dynamics_outputs: no readable cached ensemble for {env_id} seed {seed} (--train trains it)")
    bars = types.SimpleNamespace(progress=lambda total, desc: ProgressBar(total=total, desc=desc, mininterval=30))
    return train_and_cache_dynamics(path, data, config, with_reward, seed, CPU, logger=bars)


def main(
    agent_name: str,
    task_id: str,
    seed: int,
    overrides: list[str],
    budget: str = "standard",
    mse_updates: int = 0,
    train: bool = False,
) -> None:
    """Print the group table (and the reward by action size) for the agent's cached ensemble on the task, and with
    ``mse_updates`` the plain network's errors beside it; with ``train``, train and cache a missing ensemble."""
    torch.set_num_threads(1)
    task, cls = get_task(task_id), resolve_agent(agent_name)
    config = task_config(cls, task, budget, overrides)
    with_reward = uses_true_reward(cls)
    data = load_offline_data(task, with_rewards=with_reward).all()
    model, report = agent_ensemble(data, task.env_id, config.dynamics, with_reward, seed, train)
    print(f"ensemble: {report['epochs']} epochs, early stop {report['early_stopped']}")
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(data.obs), min(DATA_ROWS, len(data.obs)), replace=False)
    targets = ensemble_targets(data, with_reward)
    obs, action, target = data.obs[rows], data.action[rows], targets[rows]
    groups = output_groups(task.env_id, data.obs.shape[1], with_reward)
    print(f"{len(rows)} rows of D:", *group_table(model, obs, action, target, groups), sep="\n")
    print(termination_line(model, obs, action, data.next_obs[rows], termination_fn(task.env_id), seed))
    if with_reward:
        print(*reward_by_action_size(model, data, rng), sep="\n")
    if mse_updates:
        print(mse_baseline(data, targets, config.dynamics, rows, groups, mse_updates, seed))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", required=True, help="a model-based agent (its config has dynamics)")
    parser.add_argument("--task", required=True)
    parser.add_argument("--seed", type=int, required=True, help="the run's seed (its ensemble's)")
    parser.add_argument("--budget", default="standard")
    parser.add_argument("--set", nargs="+", default=[], dest="overrides", help="fields the run set")
    parser.add_argument("--mse-baseline", type=int, default=0, metavar="N", help="train the plain network N updates")
    parser.add_argument("--train", action="store_true", help="train and cache the ensemble where it is missing")
    args = parser.parse_args()
    main(args.agent, args.task, args.seed, args.overrides, args.budget, args.mse_baseline, args.train)
