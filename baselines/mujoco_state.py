"""Setting a MuJoCo environment's state from an observation, for ground truth from the real simulator.

With default kwargs, Hopper-v5 and HalfCheetah-v5 observe ``qpos[1:] ++ qvel``
and Ant-v5 ``qpos[2:] ++ qvel ++ contact forces``; the dropped x (and y)
positions do not affect the dynamics, so they are set to 0. Hopper clips the
observed velocities to ±10, so a state whose velocity was clipped is only
approximately restored.
"""

from __future__ import annotations

import numpy as np

from offirl_bench.envs import make_env
from offirl_bench.tasks import env_family

DROPPED_POSITIONS = {"Hopper": 1, "HalfCheetah": 1, "Ant": 2}


def set_state_from_obs(env, obs: np.ndarray) -> None:
    """Put ``env`` (a Gymnasium MuJoCo env, already reset) in the state ``obs`` was observed in."""
    base = env.unwrapped
    dropped = DROPPED_POSITIONS[env_family(base.spec.id)] if base.spec else 1
    nq, nv = base.model.nq, base.model.nv
    qpos = np.concatenate([np.zeros(dropped), obs[: nq - dropped]])
    qvel = obs[nq - dropped : nq - dropped + nv]
    base.set_state(qpos.astype(np.float64), qvel.astype(np.float64))


def real_rollouts(env_id: str, starts: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Observations after each of ``actions[:, t]`` from each start state; shape ``(N, H, obs_dim)``.

    A rollout that terminates keeps its last observation for the remaining steps.
    """

    env = make_env(env_id)
    env.reset(seed=0)
    out = np.zeros((len(starts), actions.shape[1], starts.shape[1]))
    for i, start in enumerate(starts):
        env.reset(seed=i)
        set_state_from_obs(env, start)
        obs = start
        for t in range(actions.shape[1]):
            obs, _, terminated, _, _ = env.step(actions[i, t])
            out[i, t] = obs
            if terminated:
                out[i, t + 1 :] = obs
                break
    env.close()
    return out
