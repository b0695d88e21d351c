"""A batch of independent Gymnasium environments, stepped together and each reset on its own seed.

The evaluator and the dataset builder both need "step every environment with one batched policy call,
reset only those whose episode ended". Gymnasium's vector environments do that only from 1.1 on (the
``autoreset_mode`` argument and ``reset_mask``); this class does the same on every Gymnasium 1.x, with the
same ``gym.make`` wrappers per environment, so results are identical to a synchronous vector environment
with autoreset disabled.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

KNOWN_MUJOCO_NOTICES = ("compiler attribute 'settotalmass' is deprecated",)
"""MuJoCo warnings about Gymnasium's own model files, which a user can do nothing about (``HalfCheetah-v5``'s
``settotalmass``, deprecated in MuJoCo 4, is printed at every environment made): they are dropped. Every other
MuJoCo warning is printed as MuJoCo prints it."""


def make_env(env_id: str, **kwargs) -> gym.Env:
    """``gymnasium.make``, with MuJoCo's warnings about Gymnasium's model files left out (see
    :data:`KNOWN_MUJOCO_NOTICES`). Every environment of the suite is made here."""
    _filter_mujoco_warnings()
    return gym.make(env_id, **kwargs)


def _filter_mujoco_warnings() -> None:
    import mujoco

    if hasattr(mujoco, "set_mju_user_warning") and mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_print_mujoco_warning)


def _print_mujoco_warning(message: str) -> None:
    if not message.startswith(KNOWN_MUJOCO_NOTICES):
        print(f"WARNING: {message}", file=sys.stderr)


class EnvBatch:
    """``num_envs`` copies of one environment; observations, rewards and flags come back stacked."""

    def __init__(self, env_id: str, num_envs: int, env_kwargs: dict | None = None):
        self.envs = [make_env(env_id, **(env_kwargs or {})) for _ in range(num_envs)]

    def __enter__(self) -> EnvBatch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def reset(self, seeds: list[int]) -> np.ndarray:
        """Reset every environment, ``i`` with ``seeds[i]``; the stacked first observations."""
        return np.stack([env.reset(seed=seed)[0] for env, seed in zip(self.envs, seeds)])

    def reset_ended(self, obs: np.ndarray, ended: np.ndarray, seeds: list) -> np.ndarray:
        """Reset the environments where ``ended`` is true (``i`` with ``seeds[i]``); ``obs`` with those rows new."""
        obs = obs.copy()
        for i in np.flatnonzero(ended):
            obs[i] = self.envs[i].reset(seed=seeds[i])[0]
        return obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step environment ``i`` with ``actions[i]``: stacked observations, rewards, terminations, truncations."""
        results = [env.step(action) for env, action in zip(self.envs, actions)]
        obs, reward, terminated, truncated, _ = zip(*results)
        return (
            np.stack(obs),
            np.asarray(reward, dtype=np.float64),
            np.asarray(terminated, dtype=bool),
            np.asarray(truncated, dtype=bool),
        )

    def close(self) -> None:
        """Close every environment."""
        for env in self.envs:
            env.close()
