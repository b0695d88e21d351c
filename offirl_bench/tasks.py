"""The task registry, modelled on Gymnasium's ``EnvSpec`` registry.

A task is a set of expert demonstrations plus an exploratory dataset, both
Minari dataset ids, an environment to evaluate in, and a fixed evaluation
protocol. Third parties add tasks through the ``offirl_bench.tasks`` entry-point
group: each entry point loads to a :class:`TaskSpec`, a list of them, or a
function that calls :func:`register_task`.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from importlib.metadata import entry_points

from gymnasium.envs.registration import parse_env_id

from offirl_bench.errors import UserError
from offirl_bench.evaluate import EvalProtocol

ENVIRONMENTS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "ant": "Ant-v5"}
"""Short environment names and their Gymnasium ids (default kwargs, as Minari's MuJoCo datasets)."""

EXPLORATORY_KINDS = {"mixed": ("medium", "random"), "medium": ("medium",), "random": ("random",)}
"""Task variants and the exploratory dataset kinds each one hands out."""


@dataclass(frozen=True)
class TaskSpec:
    """Everything that defines one benchmark task."""

    id: str
    """The task's name, ``<env>-<variant>`` for the built-in ones."""
    env_id: str
    """Gymnasium id of the environment the policy is evaluated in."""
    expert_dataset: str
    """Minari id of the dataset the expert demonstrations are taken from."""
    exploratory_datasets: tuple[str, ...]
    """Minari ids of the exploratory (unlabelled) datasets."""
    expert_episodes: int = 10
    """How many expert episodes the task hands out (the first ones of the expert dataset)."""
    env_kwargs: dict = field(default_factory=dict)
    """Keyword arguments of ``gymnasium.make``."""
    protocol: EvalProtocol = field(default_factory=lambda: EvalProtocol(episodes=10))
    """The evaluation protocol of every run on this task."""
    ref_min_score: float | None = None
    """Return of a random policy; ``None`` reads it from the expert dataset's metadata."""
    ref_max_score: float | None = None
    """Return of the expert; ``None`` reads it from the expert dataset's metadata."""
    description: str = ""
    """One line for ``offirl-bench tasks``."""

    @property
    def datasets(self) -> tuple[str, ...]:
        """Every dataset id the task needs, expert first."""
        return (self.expert_dataset, *self.exploratory_datasets)


_REGISTRY: dict[str, TaskSpec] = {}
_plugins_loaded = False


def dataset_id(env: str, kind: str) -> str:
    """The suite's Minari id for one environment and dataset kind."""
    return f"offirl/{env}/{kind}-v0"


def dataset_env(minari_id: str) -> str:
    """The environment part of a suite dataset id: ``offirl/hopper/medium-v0`` -> ``hopper``."""
    from minari.dataset.minari_dataset import parse_dataset_id

    namespace, _, _ = parse_dataset_id(minari_id)
    return (namespace or "").rsplit("/", 1)[-1]


def sibling_dataset(minari_id: str, kind: str) -> str:
    """The id of another kind of dataset of the same environment: ``(offirl/hopper/medium-v0, expert)`` ->
    ``offirl/hopper/expert-v0``."""
    return dataset_id(dataset_env(minari_id), kind)


def env_family(env_id: str) -> str:
    """The environment's name without namespace or version, as Gymnasium parses it: ``Hopper-v5`` -> ``Hopper``."""
    _, name, _ = parse_env_id(env_id)
    return name


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add a task to the registry; an id that is taken is an error."""
    if spec.id in _REGISTRY:
        raise UserError(f"task {spec.id!r} is already registered")
    _REGISTRY[spec.id] = spec
    return spec


def get_task(task_id: str) -> TaskSpec:
    """Look a task up by id, suggesting close names on a typo."""
    tasks = registered_tasks()
    if task_id not in tasks:
        close = difflib.get_close_matches(task_id, list(tasks), n=3)
        hint = f"; did you mean {' or '.join(close)}?" if close else f"; known tasks: {', '.join(sorted(tasks))}"
        raise UserError(f"unknown task {task_id!r}{hint}")
    return tasks[task_id]


def registered_tasks() -> dict[str, TaskSpec]:
    """Every task: the built-in ones and those of installed plugins."""
    _load_plugins()
    return dict(_REGISTRY)


def _load_plugins() -> None:
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for entry in entry_points(group="offirl_bench.tasks"):
        loaded = entry.load()
        specs = loaded if isinstance(loaded, (list, tuple)) else [loaded]
        for spec in specs:
            if isinstance(spec, TaskSpec):
                register_task(spec)
            elif callable(spec):
                spec()


def _register_builtin_tasks() -> None:
    for env, env_id in ENVIRONMENTS.items():
        for variant, kinds in EXPLORATORY_KINDS.items():
            register_task(
                TaskSpec(
                    id=f"{env}-{variant}",
                    env_id=env_id,
                    expert_dataset=dataset_id(env, "expert"),
                    exploratory_datasets=tuple(dataset_id(env, kind) for kind in kinds),
                    description=f"{env_id}: 10 expert episodes + {' and '.join(kinds)} exploratory data",
                )
            )


_register_builtin_tasks()
