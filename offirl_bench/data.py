"""What an agent is handed: a task's datasets as arrays, without rewards.

The reward rule lives here and nowhere else: :func:`load_offline_data` copies
rewards into :class:`OfflineData` only when asked to, and the runner asks only
for agents whose class declares ``uses_true_reward = True``.
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import sys
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from offirl_bench.dataset_builder import (
    build_dataset,
    episodes_sha256,
    load_recipes,
    read_manifest,
    reference_scores,
    suite_datasets_dir,
)
from offirl_bench.errors import UserError
from offirl_bench.results import write_file_atomically
from offirl_bench.tasks import TaskSpec, sibling_dataset


@dataclass
class Transitions:
    """Transitions of one part of a task's data, as flat arrays (one row per transition)."""

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    timestep: np.ndarray
    """Step index of the transition within its episode (0 for the first)."""
    episode_id: np.ndarray
    """Index of the transition's episode within this part."""
    episode_starts: np.ndarray
    """The first observation of every episode, shape ``(episodes, obs_dim)``."""
    reward: np.ndarray | None = None
    """The true reward: ``None`` unless the agent declares that it uses it."""

    def __len__(self) -> int:
        return len(self.obs)

    @classmethod
    def concatenate(cls, parts: list[Transitions]) -> Transitions:
        """One part from several, episode ids renumbered so they stay distinct."""
        offset, shifted = 0, []
        for part in parts:
            shifted.append(part.episode_id + offset)
            offset += len(part.episode_starts)
        arrays = {
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in fields(cls)
            if f.name not in ("episode_id", "reward")
        }
        rewards = None if any(p.reward is None for p in parts) else np.concatenate([p.reward for p in parts])
        return cls(episode_id=np.concatenate(shifted), reward=rewards, **arrays)


@dataclass
class OfflineData:
    """A task's data: a few expert demonstrations and a large exploratory dataset."""

    expert: Transitions
    exploratory: Transitions
    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    env_id: str
    has_rewards: bool = False
    """True only for agents that declare they use the true reward."""

    def all(self) -> Transitions:
        """``D = D_E ∪ D_b``: expert and exploratory transitions together."""
        return Transitions.concatenate([self.expert, self.exploratory])


def episodes_to_transitions(episodes: list, with_rewards: bool) -> Transitions:
    """Flatten Minari episodes into :class:`Transitions` (float32 arrays)."""
    parts: dict[str, list] = {
        k: [] for k in ("obs", "action", "next_obs", "terminated", "truncated", "timestep", "episode_id", "reward")
    }
    starts = []
    for index, episode in enumerate(episodes):
        observations = np.asarray(episode.observations, dtype=np.float32)
        length = len(episode.actions)
        parts["obs"].append(observations[:-1])
        parts["next_obs"].append(observations[1:])
        parts["action"].append(np.asarray(episode.actions, dtype=np.float32))
        parts["terminated"].append(np.asarray(episode.terminations, dtype=bool))
        parts["truncated"].append(np.asarray(episode.truncations, dtype=bool))
        parts["timestep"].append(np.arange(length, dtype=np.int64))
        parts["episode_id"].append(np.full(length, index, dtype=np.int64))
        parts["reward"].append(np.asarray(episode.rewards, dtype=np.float32))
        starts.append(observations[0])
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    reward = arrays.pop("reward")
    return Transitions(**arrays, episode_starts=np.stack(starts), reward=reward if with_rewards else None)


def _unreadable(dataset_id: str, exc: Exception) -> UserError:
    return UserError(
        f"dataset {dataset_id} is unreadable ({type(exc).__name__}: {exc}); "
        f"rebuild it with `offirl-bench datasets build --force`"
    )


def load_minari_dataset(dataset_id: str):
    """Open a local Minari dataset; an unreadable one is a one-line error."""
    import minari

    try:
        return minari.load_dataset(dataset_id)
    except Exception as exc:
        raise _unreadable(dataset_id, exc) from exc


@dataclass(frozen=True)
class LoadedDataset:
    """A local dataset read once: its transitions (with rewards), per-episode offsets and its SHA-256."""

    transitions: Transitions
    episode_offsets: np.ndarray
    """Index of each episode's first transition, plus the total at the end."""
    sha256: str


ARRAY_CACHE = "offirl_arrays.npz"
"""Flat copy of a dataset's arrays beside its Minari files: a 2M-step dataset loads in seconds, not minutes."""


@functools.lru_cache(maxsize=8)
def _read_dataset(store: str, dataset_id: str, source_digest: str) -> LoadedDataset:
    from minari.storage import get_dataset_path

    cache = Path(get_dataset_path(dataset_id)) / ARRAY_CACHE
    cached = _read_array_cache(cache, source_digest)
    if cached is not None:
        return cached
    dataset = load_minari_dataset(dataset_id)
    try:
        episodes = list(dataset.iterate_episodes())
        transitions = episodes_to_transitions(episodes, with_rewards=True)
        sha = episodes_sha256(episodes)
    except Exception as exc:
        raise _unreadable(dataset_id, exc) from exc
    offsets = np.concatenate([[0], np.cumsum([len(e.actions) for e in episodes])])
    loaded = LoadedDataset(transitions, offsets, sha)
    _write_array_cache(cache, loaded, source_digest)
    return loaded


def _arrays_digest(loaded: LoadedDataset) -> str:
    """SHA-256 of the cached arrays themselves, so that a cache edited after it was written is noticed."""
    digest = hashlib.sha256(np.ascontiguousarray(loaded.episode_offsets).tobytes())
    for f in fields(Transitions):
        value = getattr(loaded.transitions, f.name)
        if value is not None:
            digest.update(f.name.encode() + np.ascontiguousarray(value).tobytes())
    return digest.hexdigest()


def _read_array_cache(path: Path, source_digest: str) -> LoadedDataset | None:
    """The cache, if it was made from exactly these Minari files and has not changed since; else ``None``."""
    try:
        with np.load(path) as blob:
            if str(blob["source_digest"]) != source_digest:
                return None
            arrays = {f.name: blob[f.name] for f in fields(Transitions)}
            loaded = LoadedDataset(Transitions(**arrays), blob["episode_offsets"], str(blob["sha256"]))
            return loaded if _arrays_digest(loaded) == str(blob["arrays_digest"]) else None
    except (OSError, KeyError, ValueError):
        return None


def _write_array_cache(path: Path, loaded: LoadedDataset, source_digest: str) -> None:
    buffer = io.BytesIO()
    arrays = {f.name: getattr(loaded.transitions, f.name) for f in fields(Transitions)}
    np.savez(
        buffer,
        source_digest=source_digest,
        arrays_digest=_arrays_digest(loaded),
        episode_offsets=loaded.episode_offsets,
        sha256=loaded.sha256,
        **arrays,
    )
    try:
        write_file_atomically(path, buffer.getvalue())
    except OSError:
        pass  # a read-only store: the next run reads the Minari files again


def source_digest(dataset_id: str) -> str:
    """SHA-256 of the bytes of a local dataset's Minari files (its ``data/`` folder), names included."""
    from minari.storage import get_dataset_path

    data_dir = Path(get_dataset_path(dataset_id)) / "data"
    digest = hashlib.sha256()
    for path in sorted(data_dir.iterdir()) if data_dir.exists() else []:
        digest.update(path.name.encode())
        with path.open("rb") as f:
            while chunk := f.read(1 << 22):
                digest.update(chunk)
    return digest.hexdigest()


def read_dataset(dataset_id: str) -> LoadedDataset:
    """A local dataset as arrays, read through its flat cache only when the cache was made from the Minari
    files as they are now (their bytes are hashed each time) and is itself unchanged; its ``sha256`` is then the
    checksum of exactly the data handed out. A corrupt dataset is a one-line error."""
    return _read_dataset(os.environ.get("MINARI_DATASETS_PATH", ""), dataset_id, source_digest(dataset_id))


def read_transitions(dataset_id: str, episodes: range | None = None, with_rewards: bool = False) -> Transitions:
    """A local dataset's episodes (all, or a range) as :class:`Transitions`, rewards only if ``with_rewards``."""
    loaded = read_dataset(dataset_id)
    full = loaded.transitions
    if episodes is None:
        episodes = range(len(full.episode_starts))
    rows = slice(loaded.episode_offsets[episodes.start], loaded.episode_offsets[episodes.stop])
    return Transitions(
        obs=full.obs[rows],
        action=full.action[rows],
        next_obs=full.next_obs[rows],
        terminated=full.terminated[rows],
        truncated=full.truncated[rows],
        timestep=full.timestep[rows],
        episode_id=full.episode_id[rows] - episodes.start,
        episode_starts=full.episode_starts[episodes.start : episodes.stop],
        reward=full.reward[rows] if with_rewards else None,
    )


def ensure_datasets(dataset_ids: tuple[str, ...], datasets_dir: Path | None = None) -> None:
    """Make sure every dataset is in the local Minari store: build it from its recipe, else download it."""
    import minari

    datasets_dir = datasets_dir or suite_datasets_dir()
    local = set(minari.list_local_datasets())
    recipes = load_recipes(datasets_dir)
    ref_cache: dict[str, tuple[float, float]] = {}
    for dataset_id in dataset_ids:
        if dataset_id in local:
            continue
        if dataset_id in recipes:
            _build_on_first_use(recipes[dataset_id], recipes, datasets_dir, ref_cache)
        else:
            _download(dataset_id)


def _build_on_first_use(recipe, recipes, datasets_dir: Path, ref_cache: dict) -> None:
    manifest = read_manifest(datasets_dir)
    print(f"offirl-bench: building dataset {recipe.dataset_id} from its recipe (first use)", file=sys.stderr)
    recorded = manifest.get(recipe.dataset_id)
    if recorded is not None:
        ref_cache.setdefault(recipe.env_id, (recorded["ref_min_score"], recorded["ref_max_score"]))
    if recipe.env_id not in ref_cache:
        expert = recipes[sibling_dataset(recipe.dataset_id, "expert")]
        ref_cache[recipe.env_id] = reference_scores(expert, datasets_dir)
    entry = build_dataset(recipe, datasets_dir, ref_scores=ref_cache[recipe.env_id])
    if recorded is not None and recorded["sha256"] != entry["sha256"]:
        print(
            f"offirl-bench: warning: {recipe.dataset_id} differs from the recorded build "
            f"(sha256 {entry['sha256'][:12]} vs {recorded['sha256'][:12]})",
            file=sys.stderr,
        )


def _download(dataset_id: str) -> None:
    import minari

    print(f"offirl-bench: downloading dataset {dataset_id} with Minari", file=sys.stderr)
    try:
        minari.download_dataset(dataset_id)
    except Exception as exc:
        raise UserError(
            f"dataset {dataset_id} is not in the local Minari store, has no recipe in datasets/, "
            f"and could not be downloaded ({type(exc).__name__})"
        ) from exc


def task_reference_scores(task: TaskSpec) -> tuple[float, float]:
    """The task's (random, expert) reference returns: its own, else its expert dataset's metadata."""
    if task.ref_min_score is not None and task.ref_max_score is not None:
        return task.ref_min_score, task.ref_max_score
    meta = load_minari_dataset(task.expert_dataset).storage.metadata
    if meta.get("ref_min_score") is None or meta.get("ref_max_score") is None:
        raise UserError(f"dataset {task.expert_dataset} records no reference scores and task {task.id} sets none")
    return float(meta["ref_min_score"]), float(meta["ref_max_score"])


def load_offline_data(task: TaskSpec, with_rewards: bool = False) -> OfflineData:
    """The task's expert demonstrations and exploratory transitions; rewards only if ``with_rewards``."""
    ensure_datasets(task.datasets)
    expert_set = load_minari_dataset(task.expert_dataset)
    if expert_set.total_episodes < task.expert_episodes:
        raise UserError(
            f"{task.expert_dataset} has {expert_set.total_episodes} episodes; "
            f"task {task.id} needs {task.expert_episodes}"
        )
    expert = read_transitions(task.expert_dataset, range(task.expert_episodes), with_rewards)
    exploratory = Transitions.concatenate(
        [read_transitions(i, with_rewards=with_rewards) for i in task.exploratory_datasets]
    )
    space = expert_set.action_space
    return OfflineData(
        expert=expert,
        exploratory=exploratory,
        obs_dim=expert.obs.shape[1],
        act_dim=expert.action.shape[1],
        action_low=np.asarray(space.low, dtype=np.float32),
        action_high=np.asarray(space.high, dtype=np.float32),
        env_id=task.env_id,
        has_rewards=with_rewards,
    )


def dataset_checksums(task: TaskSpec) -> dict[str, dict]:
    """For each of the task's datasets: the SHA-256 of the local copy, its size, and whether it matches the manifest."""
    manifest = read_manifest()
    checksums = {}
    for dataset_id in task.datasets:
        loaded = read_dataset(dataset_id)
        recorded = manifest.get(dataset_id, {}).get("sha256")
        checksums[dataset_id] = {
            "sha256": loaded.sha256,
            "steps": len(loaded.transitions),
            "episodes": len(loaded.transitions.episode_starts),
            "matches_manifest": None if recorded is None else loaded.sha256 == recorded,
        }
    return checksums
