"""What the reference agents share: the seeding rule, devices, batched acting, saving and loading."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from torch import nn

from offirl_bench.config import config_from_dict
from offirl_bench.data import OfflineData
from offirl_bench.errors import UserError
from offirl_bench.logger import Logger
from offirl_bench.nn import SquashedGaussianActor, init_parameters, resolve_device
from offirl_bench.results import save_torch_atomically


class TorchAgent:
    """Base of the reference agents: a config, a seed, a device, and named torch modules.

    A subclass defines ``Config``, builds the networks of a saved agent in
    :meth:`build` from the data's dimensions, and lists what to save in
    :meth:`modules`.

    The seeding rule: the runner seeds the global RNGs once per run (for agents
    that use them); a reference agent draws every random number of its run
    (network weights, batches, actions, rollouts) from one ``torch.Generator``
    made from its seed by :meth:`make_generator` and passed down. The dynamics
    ensemble alone draws from a generator of its own, made from the same seed,
    because a cached ensemble must be the one the run would have trained.
    """

    Config: type
    uses_true_reward = False

    def __init__(self, config, *, seed: int = 0, device: str = "cpu"):
        self.config = config
        self.seed = seed
        self.device = resolve_device(device)
        self.dims: dict | None = None

    def build(self, dims: dict, generator: torch.Generator) -> None:
        """Create the networks of a saved agent for observations and actions of the given sizes."""
        raise NotImplementedError

    def modules(self) -> dict[str, nn.Module]:
        """The modules whose weights make up a saved agent."""
        raise NotImplementedError

    def run_extras(self) -> dict:
        """Facts of the training run for the run record (update counts, model quality)."""
        return {}

    def policy(self) -> nn.Module:
        """The actor whose deterministic action :meth:`act` returns."""
        return self.modules()["actor"]

    def resume(self, logger: Logger) -> bool:
        """Restore the subclass's ``load_state_dict`` from the run's checkpoint, if there is one; whether there was.
        (Every resumable piece has ``state_dict``/``load_state_dict``; an agent's gathers its pieces'.)"""
        checkpoint = logger.load_checkpoint()
        if checkpoint is None:
            return False
        with logger.restoring():
            self.load_state_dict(checkpoint)
        return True

    def make_generator(self) -> torch.Generator:
        """The run's one generator, on the agent's device, seeded with the agent's seed."""
        return torch.Generator(device=self.device).manual_seed(self.seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations."""
        return self.act_with(self.policy(), obs)

    @torch.no_grad()
    def act_with(self, actor: nn.Module, obs: np.ndarray) -> np.ndarray:
        """``actor``'s deterministic actions for a batch of observations."""
        if self.dims is None:
            raise RuntimeError("act() before fit() or load()")
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        return actor.deterministic(obs_t).cpu().numpy()

    def save(self, path: Path) -> None:
        """Write the config, the data dimensions and every module's weights."""
        save_torch_atomically(
            {
                "config": dataclasses.asdict(self.config),
                "dims": self.dims,
                "seed": self.seed,
                "modules": {k: m.state_dict() for k, m in self.modules().items()},
            },
            path,
        )

    @classmethod
    def load(cls, path: Path, device: str = "cpu") -> TorchAgent:
        """Read an agent written by :meth:`save` (``weights_only``, so no code runs on load)."""
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            agent = cls(config_from_dict(cls.Config, blob["config"]), seed=blob["seed"], device=device)
            agent.dims = blob["dims"]
            agent.build(blob["dims"], agent.make_generator())
            for name, module in agent.modules().items():
                module.load_state_dict(blob["modules"][name])
        except Exception as exc:
            raise UserError(f"cannot load agent checkpoint {path}: {type(exc).__name__}: {exc}") from exc
        return agent


def actor_for(dims: dict, hidden: int, layers: int, generator: torch.Generator) -> SquashedGaussianActor:
    """A squashed-Gaussian actor for the data's sizes and action bounds, drawn from ``generator`` on its device."""
    low, high = torch.tensor(dims["action_low"]), torch.tensor(dims["action_high"])
    actor = SquashedGaussianActor(dims["obs_dim"], dims["act_dim"], hidden, layers, low, high)
    return init_parameters(actor.to(generator.device), generator)


def data_dims(data: OfflineData) -> dict:
    """The sizes and action bounds the networks are built for."""
    return {
        "obs_dim": data.obs_dim,
        "act_dim": data.act_dim,
        "action_low": data.action_low.tolist(),
        "action_high": data.action_high.tolist(),
    }


def to_tensors(transitions, device: torch.device, keys=("obs", "action", "next_obs")) -> dict[str, torch.Tensor]:
    """Chosen arrays of a :class:`~offirl_bench.data.Transitions` as resident float tensors."""
    return {k: torch.as_tensor(np.asarray(getattr(transitions, k), dtype=np.float32), device=device) for k in keys}


def row_indices(
    n: int,
    size: int,
    generator: torch.Generator | None,
    expert_rows: int = 0,
    expert_fraction: float = -1.0,
    device: torch.device | None = None,
) -> torch.Tensor:
    """``n`` row indices of ``D`` (``size`` rows, the first ``expert_rows`` of them ``D_E``'s, as
    :meth:`~offirl_bench.data.OfflineData.all` puts them): uniform over ``D``, or with a share ``expert_fraction``
    from ``D_E`` and the rest from ``D_b``. A negative share, or no expert rows, is the uniform draw. They lie on
    ``generator``'s device, or without a generator (torch's global one) on ``device``."""
    device = generator.device if generator is not None else device
    if expert_fraction < 0 or expert_rows == 0:
        return torch.randint(size, (n,), generator=generator, device=device)
    n_expert = int(round(n * expert_fraction))
    expert = torch.randint(expert_rows, (n_expert,), generator=generator, device=device)
    other = torch.randint(expert_rows, size, (n - n_expert,), generator=generator, device=device)
    return torch.cat([expert, other])


def sample_rows(tensors: dict[str, torch.Tensor], batch_size: int, generator: torch.Generator) -> dict:
    """A uniform batch of rows, the same rows from every tensor."""
    idx = row_indices(batch_size, len(next(iter(tensors.values()))), generator)
    return {k: v[idx] for k, v in tensors.items()}
