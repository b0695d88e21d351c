"""The one evaluation protocol: every agent and every behaviour policy is scored here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from offirl_bench.envs import EnvBatch
from offirl_bench.errors import UserError

ActFn = Callable[[np.ndarray], np.ndarray]
CostFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
SATURATED_COST = 0.99
"""A learned cost above this counts as saturated: the learner's reward there has (almost) no gradient left."""


@dataclass(frozen=True)
class EvalProtocol:
    """How a policy is evaluated: a fixed list of episode seeds and deterministic actions."""

    episodes: int = 10
    """Evaluation episodes; every one is run to its end."""
    first_seed: int = 1_000_000
    """Episode ``i`` resets its environment with seed ``first_seed + i``."""
    num_envs: int = 10
    """Environments stepped together, with one batched policy call per step."""

    def seeds(self) -> list[int]:
        """The reset seed of each evaluation episode."""
        return [self.first_seed + i for i in range(self.episodes)]


def episode_returns(
    act: ActFn, env_id: str, env_kwargs: dict, seeds: list[int], num_envs: int = 10, cost_fn: CostFn | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Run one episode per seed to its end; per-episode returns and lengths in seed order, and the learned cost
    of every visited state-action pair when ``cost_fn`` is given (else ``None``).

    Episode ``j`` runs on environment ``j % num_envs``, so the set of episodes is
    fixed in advance and short episodes are not favoured over long ones.
    """
    num_envs = max(1, min(num_envs, len(seeds)))
    queues = [list(range(j, len(seeds), num_envs)) for j in range(num_envs)]
    returns = np.zeros(len(seeds))
    lengths = np.zeros(len(seeds), dtype=np.int64)
    costs: list[np.ndarray] = []
    with EnvBatch(env_id, num_envs, env_kwargs) as envs:
        action_dim = envs.envs[0].action_space.shape
        current = [queue.pop(0) for queue in queues]
        obs = envs.reset([seeds[j] for j in current])
        active = np.ones(num_envs, dtype=bool)
        while active.any():
            action = checked_actions(act(obs.astype(np.float32)), (num_envs, *action_dim))
            if cost_fn is not None:
                costs.append(np.asarray(cost_fn(obs[active].astype(np.float32), action[active]), dtype=np.float64))
            obs, reward, terminated, truncated = envs.step(action)
            for i in np.flatnonzero(active):
                returns[current[i]] += reward[i]
                lengths[current[i]] += 1
            ended = terminated | truncated
            if ended.any():
                obs = _start_next_episodes(envs, obs, ended, queues, current, active, seeds)
    return returns, lengths, (np.concatenate(costs) if cost_fn is not None else None)


def checked_actions(action, shape: tuple[int, ...]) -> np.ndarray:
    """The policy's actions as a float array of ``shape``; anything else is a one-line error naming what was wrong."""
    if not isinstance(action, np.ndarray):
        raise UserError(f"the agent's act() returned a {type(action).__name__}, not a numpy array of shape {shape}")
    if action.shape != shape:
        raise UserError(f"the agent's act() returned shape {action.shape}; expected {shape} (a batch of actions)")
    if not np.issubdtype(action.dtype, np.number) or not np.isfinite(action).all():
        raise UserError(f"the agent's act() returned non-finite or non-numeric actions (dtype {action.dtype})")
    return action


def _start_next_episodes(envs: EnvBatch, obs, ended, queues, current, active, seeds) -> np.ndarray:
    """Reset every environment whose episode ended; an idle one (its queue done) is reset only to stay steppable."""
    reset_seeds = [None] * len(current)
    for i in np.flatnonzero(ended & active):
        if queues[i]:
            current[i] = queues[i].pop(0)
            reset_seeds[i] = seeds[current[i]]
        else:
            active[i] = False
    return envs.reset_ended(obs, ended, reset_seeds)


def normalized_score(mean_return: float, ref_min: float, ref_max: float) -> float:
    """D4RL's normalised score: 0 for the random policy, 100 for the expert."""
    return 100.0 * (mean_return - ref_min) / (ref_max - ref_min)


def evaluate(
    act: ActFn,
    env_id: str,
    env_kwargs: dict,
    protocol: EvalProtocol,
    ref_min: float | None = None,
    ref_max: float | None = None,
    cost_fn: CostFn | None = None,
) -> dict:
    """Evaluate ``act`` under ``protocol``; the normalised score is included when reference scores are given, and
    the learned cost on the visited pairs (its mean, and the fraction above :data:`SATURATED_COST`) when
    ``cost_fn`` is."""
    returns, lengths, costs = episode_returns(act, env_id, env_kwargs, protocol.seeds(), protocol.num_envs, cost_fn)
    result = {
        "returns": returns.tolist(),
        "lengths": lengths.tolist(),
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "mean_length": float(lengths.mean()),
    }
    if ref_min is not None and ref_max is not None:
        result["normalized_score"] = normalized_score(result["mean_return"], ref_min, ref_max)
    if costs is not None:
        result["mean_cost"] = float(costs.mean())
        result["cost_saturation"] = float((costs > SATURATED_COST).mean())
    return result
