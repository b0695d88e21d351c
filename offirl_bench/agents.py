"""The Agent interface and how an agent name is resolved to a class.

The smallest agent is a class with ``fit(data, *, logger)`` and ``act(obs)``. Everything else is optional,
and what an agent leaves out it loses (the runner says so once): without ``Config`` it has no config fields to
``--set`` (the budgets all mean the same); without ``BUDGETS`` every budget runs its defaults; without
``save``/``load`` a run keeps no weights (``--resume`` still works if ``fit`` checkpoints with the logger). A
complete agent:

.. code-block:: python

    class MyAgent:
        Config = MyConfig                 # a dataclass, optionally with BUDGETS and BOUNDS
        uses_true_reward = False          # True only for upper bounds such as COMBO
        def __init__(self, config, *, seed, device): ...
        def fit(self, data, *, logger): ...
        def act(self, obs): ...           # a batch of observations in, a batch of actions out
        def save(self, path): ...
        @classmethod
        def load(cls, path, device="cpu"): ...

IRL agents also define ``cost(obs, action) -> np.ndarray``; an agent may define ``curve_policies() -> {name:
act}``, more policies each learning-curve point scores beside ``act``. Names resolve
through the ``offirl_bench.agents`` entry points, then as ``module:Class`` or
``path/to/file.py:Class``.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.util
import sys
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from offirl_bench.errors import UserError

if TYPE_CHECKING:
    from offirl_bench.data import OfflineData
    from offirl_bench.logger import Logger

REQUIRED_METHODS = ("fit", "act")


@runtime_checkable
class Agent(Protocol):
    """What the suite asks of every agent."""

    def fit(self, data: OfflineData, *, logger: Logger) -> None:
        """Train offline on ``data``, reporting through ``logger`` and checkpointing with it."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations."""


def registered_agents() -> dict[str, object]:
    """The ``offirl_bench.agents`` entry points, by name."""
    return {entry.name: entry for entry in entry_points(group="offirl_bench.agents")}


def resolve_agent(spec: str) -> type:
    """An agent class from an entry-point name, ``module:Class`` or ``path/to/file.py:Class``."""
    agents = registered_agents()
    if spec in agents:
        cls = agents[spec].load()
    elif ":" in spec:
        cls = _load_by_path(spec)
    else:
        close = difflib.get_close_matches(spec, list(agents), n=3)
        hint = f"; did you mean {' or '.join(close)}?" if close else f"; registered agents: {', '.join(sorted(agents))}"
        raise UserError(f"unknown agent {spec!r}{hint} (a custom agent is given as module:Class or file.py:Class)")
    check_agent_class(cls, spec)
    return cls


def _load_by_path(spec: str) -> type:
    target, _, class_name = spec.rpartition(":")
    if target.endswith(".py"):
        module = _import_file(Path(target))
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise UserError(f"cannot import agent module {target!r}: {exc}") from exc
    if not hasattr(module, class_name):
        raise UserError(f"{target} has no class {class_name!r}")
    return getattr(module, class_name)


def _import_file(path: Path):
    if not path.is_file():
        raise UserError(f"agent file {path} does not exist")
    name = f"offirl_user_agent_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise UserError(f"cannot import agent file {path}: {type(exc).__name__}: {exc}") from exc
    return module


@dataclasses.dataclass
class NoConfig:
    """The config of an agent that declares none: no fields."""


def check_agent_class(cls, spec: str) -> None:
    """Reject anything that is not an agent class, with a line saying what is missing."""
    if not isinstance(cls, type):
        raise UserError(f"{spec} is not a class")
    missing = [m for m in REQUIRED_METHODS if not callable(getattr(cls, m, None))]
    if missing:
        raise UserError(f"{spec} is not an agent: it lacks {', '.join(missing)}")


def config_class(cls: type) -> type:
    """The agent's ``Config`` dataclass, or :class:`NoConfig` when it declares none."""
    return getattr(cls, "Config", NoConfig)


def what_it_lacks(cls: type) -> list[str]:
    """What an agent class leaves out of the complete interface, each with what that costs."""
    lacks = []
    if not hasattr(cls, "Config"):
        lacks.append("no Config (nothing to --set)")
    elif not hasattr(cls.Config, "BUDGETS"):
        lacks.append("no BUDGETS (every budget runs the defaults)")
    if not (callable(getattr(cls, "save", None)) and callable(getattr(cls, "load", None))):
        lacks.append("no save/load (the run keeps no weights)")
    return lacks


def make_agent(cls: type, config, seed: int, device: str):
    """An instance of ``cls``: ``cls(config, seed=, device=)``, or ``cls()`` for a class without a constructor."""
    if cls.__init__ is object.__init__:
        return cls()
    return cls(config, seed=seed, device=device)


def uses_true_reward(cls: type) -> bool:
    """Whether an agent class declares that it uses the true reward (only then is it handed rewards)."""
    return getattr(cls, "uses_true_reward", False) is True


def agent_description(cls: type) -> str:
    """The first line of an agent class's docstring."""
    return (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""


def has_cost(agent: object) -> bool:
    """Whether an agent exposes a learned cost ``cost(obs, action)``."""
    return callable(getattr(agent, "cost", None))
