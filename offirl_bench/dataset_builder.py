"""Builds the suite's Minari datasets from the recipes in ``datasets/``, the D4RL way.

A recipe (``datasets/recipes/<env>.json``) names, per dataset kind, the
behaviour policy (an actor checkpoint, relative to ``datasets/``, or
``random``), the collection seed, the size (``steps`` or ``episodes``) and
optionally the policy's ``arithmetic`` (``portable``, the default, for the
same bytes on every CPU, or ``torch``).
Episodes are collected on vectorised environments with one batched policy call
per step, actions sampled from the stochastic policy, and written with
``minari.create_dataset_from_buffers`` (HDF5, Minari's default storage).
Reference scores are the mean returns of the random policy and of the
expert's deterministic actions over 100 evaluation episodes.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from offirl_bench.envs import EnvBatch, make_env
from offirl_bench.errors import UserError
from offirl_bench.evaluate import EvalProtocol, evaluate
from offirl_bench.nn import PortableActor, load_actor
from offirl_bench.results import save_figure_atomically, write_file_atomically
from offirl_bench.tasks import dataset_env, dataset_id, sibling_dataset

ARITHMETIC = ("torch", "portable")
REFERENCE_EPISODES = 100
COLLECTION_ENVS = 16
REFERENCE_PROTOCOL = EvalProtocol(episodes=REFERENCE_EPISODES, first_seed=2_000_000, num_envs=20)


SHIPPED_DATASETS_DIR = Path(__file__).resolve().parent / "datasets"
"""The ``datasets`` folder shipped inside the package (package data, so an installed wheel has it too)."""


def suite_datasets_dir() -> Path:
    """The suite's ``datasets`` folder (recipes, policies, manifest): ``$OFFIRL_BENCH_DATASETS_DIR``, else
    :data:`SHIPPED_DATASETS_DIR`."""
    override = os.environ.get("OFFIRL_BENCH_DATASETS_DIR")
    return Path(override) if override else SHIPPED_DATASETS_DIR


@dataclass(frozen=True)
class DatasetRecipe:
    """How one dataset is collected."""

    dataset_id: str
    env_id: str
    kind: str
    policy: str
    """Actor checkpoint path relative to ``datasets/``, or ``random``."""
    seed: int
    steps: int | None = None
    """Collect complete episodes until at least this many transitions."""
    episodes: int | None = None
    """Or collect exactly this many episodes."""
    arithmetic: str = "portable"
    """How the policy's actions are computed: ``portable`` (:class:`~offirl_bench.nn.PortableActor`: the same
    bytes on every CPU) or ``torch`` (float32, the CPU's kernels: faster, and the same bytes only on machines of
    the same floating-point path)."""

    def __post_init__(self):
        if self.arithmetic not in ARITHMETIC:
            raise UserError(
                f"recipe of {self.dataset_id}: arithmetic must be one of {ARITHMETIC}, not {self.arithmetic!r}"
            )


def load_recipes(datasets_dir: Path | None = None) -> dict[str, DatasetRecipe]:
    """Every recipe under ``datasets/recipes``, by dataset id."""
    recipes: dict[str, DatasetRecipe] = {}
    for path in sorted((datasets_dir or suite_datasets_dir()).glob("recipes/*.json")):
        blob = json.loads(path.read_text())
        for kind, part in blob["datasets"].items():
            recipe = DatasetRecipe(dataset_id=dataset_id(blob["env"], kind), env_id=blob["env_id"], kind=kind, **part)
            recipes[recipe.dataset_id] = recipe
    return recipes


def policy_act_fn(
    policy: str, env_id: str, datasets_dir: Path, deterministic: bool, seed: int, arithmetic: str = "portable"
) -> Callable[[np.ndarray], np.ndarray]:
    """A batched action function for a recipe's policy (``random`` or an actor checkpoint), in the recipe's
    ``arithmetic``."""
    if policy == "random":
        space = make_env(env_id).action_space
        rng = np.random.default_rng(seed)
        return lambda obs: rng.uniform(space.low, space.high, size=(len(obs), *space.shape)).astype(np.float32)
    path = datasets_dir / policy
    try:
        actor, _ = load_actor(path)
    except Exception as exc:
        raise UserError(f"cannot read policy checkpoint {path}: {exc}") from exc
    if arithmetic == "portable":
        portable = PortableActor(actor, seed)
        return portable.deterministic if deterministic else portable.sample
    generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        if deterministic:
            return actor.deterministic(obs_t).numpy()
        return actor.sample(obs_t, generator)[0].numpy()

    return act


def collect_episodes(
    act: Callable[[np.ndarray], np.ndarray],
    env_id: str,
    seed: int,
    steps: int | None = None,
    episodes: int | None = None,
    num_envs: int = COLLECTION_ENVS,
    desc: str = "collect",
) -> list:
    """Collect complete episodes until ``steps`` transitions or ``episodes`` episodes.

    Episode ``k`` (in the order episodes start) resets with seed ``seed + k``;
    episodes still running when the target is reached are dropped, so every
    stored episode is complete. Returns Minari ``EpisodeBuffer``\\ s.
    """
    from minari.data_collector import EpisodeBuffer

    target = steps if steps is not None else episodes
    envs = EnvBatch(env_id, num_envs)
    started = num_envs
    obs = envs.reset([seed + i for i in range(num_envs)])
    episode_seeds = [seed + i for i in range(num_envs)]
    current = [_new_episode(o) for o in obs]
    done_buffers: list = []
    collected = 0
    bar = tqdm(
        total=target, desc=desc, unit="step" if steps is not None else "episode", mininterval=1.0, dynamic_ncols=True
    )
    try:
        while collected < target:
            action = act(obs.astype(np.float32))
            obs, reward, terminated, truncated = envs.step(action)
            finished = terminated | truncated
            for i in range(num_envs):
                _append_step(current[i], obs[i], action[i], reward[i], terminated[i], truncated[i])
            if not finished.any():
                continue
            reset_seeds = [None] * num_envs
            for i in np.flatnonzero(finished):
                done_buffers.append(_to_buffer(EpisodeBuffer, len(done_buffers), episode_seeds[i], current[i]))
                gained = len(current[i]["actions"]) if steps is not None else 1
                collected += gained
                bar.update(min(gained, max(0, target - bar.n)))
                episode_seeds[i] = reset_seeds[i] = seed + started
                started += 1
            obs = envs.reset_ended(obs, finished, reset_seeds)
            for i in np.flatnonzero(finished):
                current[i] = _new_episode(obs[i])
    finally:
        bar.close()
        envs.close()
    return done_buffers[:episodes] if episodes is not None else done_buffers


def _new_episode(first_obs: np.ndarray) -> dict:
    return {"observations": [first_obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}


def _append_step(episode: dict, obs, action, reward, terminated, truncated) -> None:
    episode["observations"].append(obs)
    episode["actions"].append(action)
    episode["rewards"].append(float(reward))
    episode["terminations"].append(bool(terminated))
    episode["truncations"].append(bool(truncated))


def _to_buffer(episode_buffer_cls, episode_id: int, seed: int, episode: dict):
    return episode_buffer_cls(
        id=episode_id,
        seed=seed,
        observations=np.asarray(episode["observations"]),
        actions=np.asarray(episode["actions"], dtype=np.float32),
        rewards=np.asarray(episode["rewards"]),
        terminations=np.asarray(episode["terminations"]),
        truncations=np.asarray(episode["truncations"]),
    )


def reference_scores(expert: DatasetRecipe, datasets_dir: Path) -> tuple[float, float]:
    """Mean returns of uniform random actions and of the expert's deterministic actions (100 episodes each), the
    expert's in its recipe's arithmetic."""
    env_id = expert.env_id
    random_act = policy_act_fn("random", env_id, datasets_dir, deterministic=True, seed=REFERENCE_PROTOCOL.first_seed)
    expert_act = policy_act_fn(expert.policy, env_id, datasets_dir, True, seed=0, arithmetic=expert.arithmetic)
    ref_min = evaluate(random_act, env_id, {}, REFERENCE_PROTOCOL)["mean_return"]
    ref_max = evaluate(expert_act, env_id, {}, REFERENCE_PROTOCOL)["mean_return"]
    return ref_min, ref_max


def dataset_sha256(dataset) -> str:
    """SHA-256 of a Minari dataset's data: every episode's arrays, in order, as float64/bool bytes."""
    return episodes_sha256(dataset.iterate_episodes())


def episodes_sha256(episodes) -> str:
    """SHA-256 of episodes (Minari ``EpisodeData`` or the ``EpisodeBuffer``\\ s they were written from)."""
    digest = hashlib.sha256()
    for episode in episodes:
        for array, dtype in (
            (episode.observations, np.float64),
            (episode.actions, np.float64),
            (episode.rewards, np.float64),
            (episode.terminations, bool),
            (episode.truncations, bool),
        ):
            digest.update(np.ascontiguousarray(np.asarray(array, dtype=dtype)).tobytes())
    return digest.hexdigest()


def build_dataset(
    recipe: DatasetRecipe,
    datasets_dir: Path | None = None,
    steps: int | None = None,
    ref_scores: tuple[float, float] | None = None,
) -> dict:
    """Collect one dataset from its recipe and write it to the local Minari store.

    ``steps`` builds a smaller copy (at most that many transitions, or as many
    episodes for an episode-sized recipe). Returns the dataset's manifest entry.
    """
    import minari

    datasets_dir = datasets_dir or suite_datasets_dir()
    expert = load_recipes(datasets_dir).get(sibling_dataset(recipe.dataset_id, "expert"))
    if ref_scores is None:
        if expert is None:
            raise UserError(f"no expert recipe for {recipe.dataset_id}: reference scores need the expert policy")
        ref_scores = reference_scores(expert, datasets_dir)
    if steps is not None and steps < 1:
        raise UserError(f"--steps must be at least 1, got {steps}")
    size = _reduced_size(recipe, steps)
    act = policy_act_fn(recipe.policy, recipe.env_id, datasets_dir, False, recipe.seed, recipe.arithmetic)
    started = time.perf_counter()
    buffers = collect_episodes(act, recipe.env_id, recipe.seed, desc=f"build {recipe.dataset_id}", **size)
    collect_s = time.perf_counter() - started
    _replace_dataset(
        recipe.dataset_id,
        buffers,
        lambda: minari.create_dataset_from_buffers(
            dataset_id=recipe.dataset_id,
            buffer=buffers,
            env=recipe.env_id,
            eval_env=recipe.env_id,
            algorithm_name=f"offirl-bench {recipe.kind}",
            ref_min_score=ref_scores[0],
            ref_max_score=ref_scores[1],
            num_episodes_average_score=REFERENCE_EPISODES,
            description=f"{recipe.kind} data for {recipe.env_id}, collected by offirl-bench from {recipe.policy}"
            + (f" (a reduced copy: {size})" if steps is not None else ""),
            author="offirl-bench",
            author_email="offirl-bench@users.noreply.github.com",
            code_permalink="https://github.com/offirl-bench/offirl-bench",
        ),
    )
    entry = manifest_entry(recipe, buffers, ref_scores)
    build_s = time.perf_counter() - started
    return {
        **entry,
        "throughput": {
            "collect_steps_per_s": entry["steps"] / collect_s,
            "build_steps_per_s": entry["steps"] / build_s,
        },
    }


def _replace_dataset(dataset_id: str, buffers: list, create: Callable[[], object]) -> None:
    """Write a dataset with ``create()`` into a staging store beside the real one, check it reads back as
    ``buffers``, and only then move it into place: a failed or interrupted build leaves the old dataset as it
    was."""
    import shutil

    import minari
    from minari.storage import get_dataset_path

    if not buffers or not any(len(b.actions) for b in buffers):
        raise UserError(f"{dataset_id}: the build collected no complete episode; the existing dataset is kept")
    store = Path(get_dataset_path(""))  # the store itself (Minari 0.5.0 requires the argument)
    store.mkdir(parents=True, exist_ok=True)
    staging = store / f".staging-{os.getpid()}"
    saved = os.environ.get("MINARI_DATASETS_PATH")
    try:
        os.environ["MINARI_DATASETS_PATH"] = str(staging)  # Minari writes where this points
        create()
        if dataset_sha256(minari.load_dataset(dataset_id)) != episodes_sha256(buffers):
            raise UserError(f"{dataset_id}: the new build does not read back as written; the existing one is kept")
        os.environ["MINARI_DATASETS_PATH"] = str(store)
        _move_into_place(staging, store, dataset_id)
    finally:
        if saved is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = saved
        shutil.rmtree(staging, ignore_errors=True)


def _move_into_place(staging: Path, store: Path, dataset_id: str) -> None:
    """Swap the staged dataset folder for the real one (the old one is renamed aside, then removed), and copy
    any namespace metadata the store does not have yet."""
    import shutil

    new, final = staging / dataset_id, store / dataset_id
    final.parent.mkdir(parents=True, exist_ok=True)
    for meta in staging.rglob("namespace_metadata.json"):
        target = store / meta.relative_to(staging)
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(meta, target)
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(new, final)
    shutil.rmtree(old, ignore_errors=True)


def _reduced_size(recipe: DatasetRecipe, steps: int | None) -> dict:
    if recipe.episodes is not None:
        return {"episodes": recipe.episodes if steps is None else min(recipe.episodes, max(1, steps))}
    return {"steps": recipe.steps if steps is None else min(recipe.steps, steps)}


def manifest_entry(recipe: DatasetRecipe, buffers: list, ref_scores: tuple[float, float]) -> dict:
    """What ``datasets/manifest.json`` records of one built dataset."""
    returns = [float(np.sum(b.rewards)) for b in buffers]
    entry = {
        "env_id": recipe.env_id,
        "kind": recipe.kind,
        "episodes": len(buffers),
        "steps": int(sum(len(b.actions) for b in buffers)),
        "mean_return": float(np.mean(returns)),
        "ref_min_score": ref_scores[0],
        "ref_max_score": ref_scores[1],
        "sha256": episodes_sha256(buffers),
    }
    if recipe.policy != "random":
        entry["checkpoint"] = recipe.policy
    return entry


def read_manifest(datasets_dir: Path | None = None) -> dict:
    """``datasets/manifest.json``, or an empty manifest."""
    path = (datasets_dir or suite_datasets_dir()) / "manifest.json"
    if not path.exists():
        return {}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"the datasets manifest {path} is unreadable ({exc})") from None
    if not isinstance(manifest, dict) or not all(
        isinstance(e, dict) and isinstance(e.get("sha256"), str) and isinstance(e.get("steps"), int)
        for e in manifest.values()
    ):
        raise UserError(f"the datasets manifest {path} is malformed: each entry needs sha256 and steps")
    return manifest


def write_manifest(entries: dict, datasets_dir: Path | None = None) -> Path:
    """Merge ``entries`` (less their machine-specific throughput and build report) into ``datasets/manifest.json``,
    atomically."""
    path = (datasets_dir or suite_datasets_dir()) / "manifest.json"
    manifest = read_manifest(datasets_dir) | {k: _recordable(v) for k, v in entries.items()}
    write_file_atomically(path, json.dumps(dict(sorted(manifest.items())), indent=2) + "\n")
    return path


def _recordable(entry: dict) -> dict:
    return {k: v for k, v in entry.items() if k not in ("throughput", "differs_from")}


D4RL_REFERENCE_SCORES = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "ant": (-325.6, 3879.7)}
"""D4RL's (random, expert) returns for its v2 MuJoCo data, for comparison with the literature only."""


def write_card(env: str, entries: dict, datasets_dir: Path | None = None) -> Path:
    """``datasets/cards/<env>.md`` and a return histogram, generated from the built datasets.

    The card holds what the data are, not how fast this machine built them, so rebuilding from the same recipes
    writes it byte for byte again and leaves a checkout clean (``datasets build`` prints the speeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import minari

    cards = (datasets_dir or suite_datasets_dir()) / "cards"
    cards.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# Dataset card: {env}",
        "",
        "Generated by `offirl-bench datasets build`; do not edit.",
        "",
        "| dataset | episodes | transitions | return mean | std | min | median | max | ref_min | ref_max |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for minari_id, entry in sorted(entries.items()):
        returns = np.array([float(np.sum(e.rewards)) for e in minari.load_dataset(minari_id).iterate_episodes()])
        lines.append(
            f"| `{minari_id}` | {entry['episodes']} | {entry['steps']} | {returns.mean():.1f} | "
            f"{returns.std():.1f} | {returns.min():.1f} | {np.median(returns):.1f} | {returns.max():.1f} | "
            f"{entry['ref_min_score']:.1f} | {entry['ref_max_score']:.1f} |"
        )
        ax.hist(returns, bins=40, alpha=0.6, label=entry["kind"])
    ax.set(xlabel="episode return", ylabel="episodes", title=f"{env}: returns by dataset kind")
    ax.legend()
    fig.tight_layout()
    save_figure_atomically(fig, cards / f"{env}-returns.png")
    plt.close(fig)
    d4rl_min, d4rl_max = D4RL_REFERENCE_SCORES.get(env, (float("nan"), float("nan")))
    lines += [
        "",
        f"For comparison with the literature only: D4RL's reference scores for {env} were "
        f"{d4rl_min:.1f} (random) and {d4rl_max:.1f} (expert); the suite normalises with its own, above.",
        "",
        f"![returns]({env}-returns.png)",
        "",
    ]
    path = cards / f"{env}.md"
    write_file_atomically(path, "\n".join(lines))
    return path


def build_env_datasets(
    env: str,
    datasets_dir: Path | None = None,
    steps: int | None = None,
    kinds: tuple[str, ...] | None = None,
    record: bool = False,
) -> dict:
    """Build every dataset of one environment's recipe (reference scores computed once).

    A full-size build is recorded in the manifest (and the environment's card) when the manifest has no entry
    for it, or when ``record`` is set; one that differs from its recorded entry leaves the manifest as it is, so
    that the runs made on the recorded build stay comparable, and is reported in its entry's ``differs_from``
    (the recorded sha256). Reduced copies are never recorded.
    """
    datasets_dir = datasets_dir or suite_datasets_dir()
    recipes = [r for r in load_recipes(datasets_dir).values() if dataset_env(r.dataset_id) == env]
    if not recipes:
        raise UserError(f"no recipe for environment {env!r} in {datasets_dir / 'recipes'}")
    expert = next((r for r in recipes if r.kind == "expert"), None)
    if expert is None:
        raise UserError(f"the recipe of {env!r} has no expert dataset")
    ref_scores = reference_scores(expert, datasets_dir)
    entries = {
        r.dataset_id: build_dataset(r, datasets_dir, steps, ref_scores)
        for r in recipes
        if kinds is None or r.kind in kinds
    }
    if steps is None:
        import minari

        write_manifest(entries_to_record(entries, read_manifest(datasets_dir), record), datasets_dir)
        recorded = {k: v for k, v in read_manifest(datasets_dir).items() if dataset_env(k) == env}
        local = set(minari.list_local_datasets())
        matches = all(recorded.get(k, {}).get("sha256") == e["sha256"] for k, e in entries.items())
        if matches and all(r.dataset_id in recorded and r.dataset_id in local for r in recipes):
            write_card(env, recorded, datasets_dir)
    return entries


def entries_to_record(entries: dict, manifest: dict, record: bool) -> dict:
    """The built ``entries`` the manifest takes: new ones, and all of them when ``record``. One that differs from
    its recorded entry gains ``differs_from`` (the recorded sha256) in ``entries`` and is left out unless ``record``."""
    chosen = {}
    for minari_id, entry in entries.items():
        recorded = manifest.get(minari_id)
        if recorded is not None and recorded["sha256"] != entry["sha256"]:
            entry["differs_from"] = recorded["sha256"]
        if record or recorded is None:
            chosen[minari_id] = entry
    return chosen
