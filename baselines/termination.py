"""Termination rules of the MuJoCo tasks, written once from Gymnasium's v5 definitions.

With default kwargs the observation drops the free x (and y) positions, so
the health checks read directly off it:

- Hopper-v5: ``obs = qpos[1:] ++ clip(qvel, ±10)``; healthy iff ``z = obs[0] > 0.7``,
  ``-0.2 < angle = obs[1] < 0.2`` and every entry of ``qpos[2:] ++ qvel = obs[1:]``
  lies in ``(-100, 100)``.
- Ant-v5: ``obs[0] = qpos[2]`` (torso z); healthy iff the state is finite and
  ``0.2 <= z <= 1.0``.
- HalfCheetah-v5: never terminates.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from offirl_bench.tasks import env_family

TerminationFn = Callable[[torch.Tensor], torch.Tensor]


def hopper_failed_checks(next_obs: torch.Tensor) -> dict[str, torch.Tensor]:
    """Hopper-v5's health checks, each true where ``next_obs`` fails it: ``height``, ``angle`` and ``range``."""
    z, angle = next_obs[..., 0], next_obs[..., 1]
    return {
        "height": ~(z > 0.7),
        "angle": ~((angle > -0.2) & (angle < 0.2)),
        "range": ~(next_obs[..., 1:].abs() < 100).all(-1),
    }


def hopper_terminated(next_obs: torch.Tensor) -> torch.Tensor:
    """Hopper-v5: unhealthy height, angle or state."""
    failed = hopper_failed_checks(next_obs)
    return failed["height"] | failed["angle"] | failed["range"]


def ant_terminated(next_obs: torch.Tensor) -> torch.Tensor:
    """Ant-v5: torso height outside [0.2, 1.0] or a non-finite state."""
    z = next_obs[..., 0]
    healthy = torch.isfinite(next_obs).all(-1) & (z >= 0.2) & (z <= 1.0)
    return ~healthy


def never_terminated(next_obs: torch.Tensor) -> torch.Tensor:
    """HalfCheetah-v5: episodes end only by time limit."""
    return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)


TERMINATION_FNS: dict[str, TerminationFn] = {
    "Hopper": hopper_terminated,
    "Ant": ant_terminated,
    "HalfCheetah": never_terminated,
}


def termination_fn(env_id: str) -> TerminationFn:
    """The rule for a Gymnasium id such as ``Hopper-v5``."""
    name = env_family(env_id)
    if name not in TERMINATION_FNS:
        raise KeyError(f"no termination rule for {env_id}; known: {', '.join(TERMINATION_FNS)}")
    return TERMINATION_FNS[name]
