"""The one evaluation protocol: every agent and every behaviour policy is scored here."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

ActFn = Callable[[np.ndarray], np.ndarray]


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


def episode_returns(act: ActFn, env_id: str, env_kwargs: dict, seeds: list[int],
                    num_envs: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Run one episode per seed to its end; returns per-episode returns and lengths, in seed order.

    Episode ``j`` runs on environment ``j % num_envs``, so the set of episodes is
    fixed in advance and short episodes are not favoured over long ones.
    """
    num_envs = max(1, min(num_envs, len(seeds)))
    queues = [list(range(j, len(seeds), num_envs)) for j in range(num_envs)]
    returns = np.zeros(len(seeds))
    lengths = np.zeros(len(seeds), dtype=np.int64)
    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode.DISABLED}, **env_kwargs)
    try:
        current = [queue.pop(0) for queue in queues]
        obs, _ = envs.reset(seed=[seeds[j] for j in current])
        active = np.ones(num_envs, dtype=bool)
        while active.any():
            obs, reward, terminated, truncated, _ = envs.step(act(obs.astype(np.float32)))
            for i in np.flatnonzero(active):
                returns[current[i]] += reward[i]
                lengths[current[i]] += 1
            ended = terminated | truncated
            if ended.any():
                obs = _start_next_episodes(envs, obs, ended, queues, current, active, seeds)
    finally:
        envs.close()
    return returns, lengths


def _start_next_episodes(envs, obs, ended, queues, current, active, seeds) -> np.ndarray:
    """Reset every environment whose episode ended; an idle one (its queue done) is reset only to stay steppable."""
    reset_seeds = [None] * len(current)
    for i in np.flatnonzero(ended & active):
        if queues[i]:
            current[i] = queues[i].pop(0)
            reset_seeds[i] = seeds[current[i]]
        else:
            active[i] = False
    new_obs, _ = envs.reset(seed=reset_seeds, options={"reset_mask": ended})
    return np.where(ended[:, None], new_obs, obs)


def normalized_score(mean_return: float, ref_min: float, ref_max: float) -> float:
    """D4RL's normalised score: 0 for the random policy, 100 for the expert."""
    return 100.0 * (mean_return - ref_min) / (ref_max - ref_min)


def evaluate(act: ActFn, env_id: str, env_kwargs: dict, protocol: EvalProtocol,
             ref_min: float | None = None, ref_max: float | None = None) -> dict:
    """Evaluate ``act`` under ``protocol``; the normalised score is included when reference scores are given."""
    returns, lengths = episode_returns(act, env_id, env_kwargs, protocol.seeds(), protocol.num_envs)
    result = {"returns": returns.tolist(), "lengths": lengths.tolist(), "mean_return": float(returns.mean()),
              "std_return": float(returns.std())}
    if ref_min is not None and ref_max is not None:
        result["normalized_score"] = normalized_score(result["mean_return"], ref_min, ref_max)
    return result
