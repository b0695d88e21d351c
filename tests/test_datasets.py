"""The dataset builder, the loader and the reward rule, on tiny datasets made on the fly."""

import json
import os

import minari
import numpy as np
import pytest
from conftest import TINY_EXPERT_EPISODES, TINY_STEPS, make_tiny_recipe

from offirl_bench.data import ensure_datasets, load_offline_data, read_dataset
from offirl_bench.dataset_builder import (
    SHIPPED_DATASETS_DIR,
    build_env_datasets,
    dataset_sha256,
    load_recipes,
    read_manifest,
)
from offirl_bench.errors import UserError
from offirl_bench.tasks import get_task


def test_built_datasets_are_minari_datasets_with_reference_scores(tiny_suite):
    for dataset_id in ("offirl/hopper/expert-v0", "offirl/hopper/medium-v0", "offirl/hopper/random-v0"):
        dataset = minari.load_dataset(dataset_id)
        meta = dataset.storage.metadata
        assert meta["ref_min_score"] < meta["ref_max_score"]
        assert dataset_sha256(dataset) == tiny_suite["entries"][dataset_id]["sha256"]
    assert minari.load_dataset("offirl/hopper/expert-v0").total_episodes == TINY_EXPERT_EPISODES
    assert minari.load_dataset("offirl/hopper/random-v0").total_steps >= TINY_STEPS
    manifest = json.loads((tiny_suite["datasets_dir"] / "manifest.json").read_text())
    entry = manifest["offirl/hopper/medium-v0"]
    assert {
        "env_id",
        "kind",
        "episodes",
        "steps",
        "mean_return",
        "ref_min_score",
        "ref_max_score",
        "sha256",
        "checkpoint",
    } <= set(entry)
    card = (tiny_suite["datasets_dir"] / "cards" / "hopper.md").read_text()
    assert "offirl/hopper/random-v0" in card and (tiny_suite["datasets_dir"] / "cards" / "hopper-returns.png").exists()


def test_episodes_are_complete_and_consistent(tiny_suite):
    for episode in minari.load_dataset("offirl/hopper/random-v0").iterate_episodes():
        assert len(episode.observations) == len(episode.actions) + 1
        assert episode.terminations[-1] or episode.truncations[-1]
        assert not (episode.terminations[:-1].any() or episode.truncations[:-1].any())


def test_build_is_deterministic(empty_store):
    make_tiny_recipe(empty_store / "datasets")
    first = build_env_datasets("hopper", steps=300, kinds=("medium",))
    second = build_env_datasets("hopper", steps=300, kinds=("medium",))
    assert first["offirl/hopper/medium-v0"].pop("throughput")["build_steps_per_s"] > 0
    second["offirl/hopper/medium-v0"].pop("throughput")
    assert first == second
    assert not (empty_store / "datasets" / "manifest.json").exists(), "reduced copies stay out of the manifest"


def test_rebuilding_writes_the_same_card(empty_store):
    """The card carries no machine-dependent figure, so a rebuild from the same recipes leaves it unchanged."""
    make_tiny_recipe(empty_store / "datasets")
    build_env_datasets("hopper")
    card = (empty_store / "datasets" / "cards" / "hopper.md").read_bytes()
    build_env_datasets("hopper")
    assert (empty_store / "datasets" / "cards" / "hopper.md").read_bytes() == card


def test_a_build_that_differs_from_the_manifest_leaves_it_unless_recorded(empty_store, capsys):
    """Another machine's build (another sha256) keeps the recorded entry and card, and says so in one line;
    ``--record`` makes it the reference."""
    from offirl_bench.cli import main

    datasets = empty_store / "datasets"
    make_tiny_recipe(datasets)
    build_env_datasets("hopper")
    manifest = json.loads((datasets / "manifest.json").read_text())
    manifest["offirl/hopper/medium-v0"]["sha256"] = "0" * 64  # as if recorded from another machine's build
    (datasets / "manifest.json").write_text(json.dumps(manifest))
    card = (datasets / "cards" / "hopper.md").read_bytes()
    assert main(["datasets", "build", "--env", "hopper", "--kind", "medium", "--force"]) == 0
    assert json.loads((datasets / "manifest.json").read_text()) == manifest
    assert (datasets / "cards" / "hopper.md").read_bytes() == card
    warnings = [line for line in capsys.readouterr().err.splitlines() if "differs from the manifest" in line]
    assert len(warnings) == 1 and "000000000000" in warnings[0]
    assert main(["datasets", "build", "--env", "hopper", "--kind", "medium", "--force", "--record"]) == 0
    recorded = json.loads((datasets / "manifest.json").read_text())["offirl/hopper/medium-v0"]
    assert recorded["sha256"] == dataset_sha256(minari.load_dataset("offirl/hopper/medium-v0"))
    assert "differs_from" not in recorded


def test_the_portable_actor_acts_as_the_torch_actor_does():
    import torch

    from offirl_bench.nn import PortableActor, SquashedGaussianActor

    torch.manual_seed(3)
    actor = SquashedGaussianActor(11, 3, 16, 2, torch.tensor([-1.0, -2.0, 0.0]), torch.tensor([1.0, 2.0, 4.0]))
    obs = np.random.default_rng(0).normal(size=(50, 11)).astype(np.float32)
    with torch.no_grad():
        expected = actor.deterministic(torch.as_tensor(obs)).numpy()
    portable = PortableActor(actor, seed=7)
    assert np.abs(portable.deterministic(obs) - expected).max() < 1e-5
    sampled = portable.sample(obs)
    assert sampled.dtype == np.float32 and (sampled >= [-1, -2, 0]).all() and (sampled <= [1, 2, 4]).all()
    assert np.array_equal(sampled, PortableActor(actor, seed=7).sample(obs))
    assert not np.array_equal(sampled, PortableActor(actor, seed=8).sample(obs))


def test_a_portable_build_is_the_same_bytes_under_other_cpu_kernels(empty_store):
    """A recipe that names no ``arithmetic`` builds portably: the same dataset with ATen and MKL held to their
    most basic code paths (what another CPU would take), in a process of its own, as here."""
    import subprocess
    import sys

    recipe_path = make_tiny_recipe(empty_store / "datasets")
    assert "arithmetic" not in json.loads(recipe_path.read_text())["datasets"]["medium"]
    here = build_env_datasets("hopper", steps=300, kinds=("medium",))["offirl/hopper/medium-v0"]["sha256"]
    script = (
        "from offirl_bench.dataset_builder import build_env_datasets as b; "
        "print(b('hopper', steps=300, kinds=('medium',))['offirl/hopper/medium-v0']['sha256'])"
    )
    other = {**os.environ, "MINARI_DATASETS_PATH": str(empty_store / "other"), "ATEN_CPU_CAPABILITY": "default"}
    other["MKL_CBWR"] = "COMPATIBLE"
    result = subprocess.run([sys.executable, "-c", script], env=other, capture_output=True, text=True, check=True)
    assert result.stdout.split()[-1] == here


def test_a_recipe_with_an_unknown_arithmetic_is_one_clear_error(empty_store):
    recipe_path = make_tiny_recipe(empty_store / "datasets")
    recipe = json.loads(recipe_path.read_text())
    recipe["datasets"]["medium"]["arithmetic"] = "float16"
    recipe_path.write_text(json.dumps(recipe))
    with pytest.raises(UserError, match="arithmetic must be one of"):
        load_recipes()


def test_rebuilding_one_kind_in_another_store_keeps_the_card(empty_store, tmp_path, monkeypatch):
    """A store holding only the rebuilt kind (a determinism check, say) leaves the card of the full build alone."""
    make_tiny_recipe(empty_store / "datasets")
    build_env_datasets("hopper")
    card = (empty_store / "datasets" / "cards" / "hopper.md").read_text()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "second-store"))
    build_env_datasets("hopper", kinds=("expert",))
    assert list(minari.list_local_datasets()) == ["offirl/hopper/expert-v0"]
    assert (empty_store / "datasets" / "cards" / "hopper.md").read_text() == card


def test_missing_dataset_is_built_on_first_use(empty_store, capsys):
    make_tiny_recipe(empty_store / "datasets")
    ensure_datasets(("offirl/hopper/random-v0",))
    assert "offirl/hopper/random-v0" in minari.list_local_datasets()
    assert "building dataset offirl/hopper/random-v0" in capsys.readouterr().err


def test_unknown_dataset_without_network_is_one_clear_error(empty_store, monkeypatch):
    def offline(dataset_id):
        raise ConnectionError("no network")

    monkeypatch.setattr(minari, "download_dataset", offline)
    with pytest.raises(UserError, match="could not be downloaded"):
        ensure_datasets(("mujoco/hopper/expert-v0",))


def test_corrupt_dataset_is_one_clear_error(tiny_suite, tmp_path, monkeypatch):
    import shutil

    store = tmp_path / "store"
    shutil.copytree(tiny_suite["store"], store)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store))
    load_offline_data(get_task("hopper-medium"))  # leaves the flat-array cache beside the files
    data_file = next((store / "offirl" / "hopper" / "medium-v0" / "data").iterdir())
    data_file.write_bytes(b"not an hdf5 file")
    with pytest.raises(UserError, match="offirl/hopper/medium-v0 is unreadable"):
        read_dataset("offirl/hopper/medium-v0")


def test_offline_data_layout(tiny_suite):
    data = load_offline_data(get_task("hopper-mixed"))
    assert len(data.expert.episode_starts) == 10
    assert data.obs_dim == 11 and data.act_dim == 3
    for part in (data.expert, data.exploratory):
        assert part.obs.dtype == np.float32 and part.action.dtype == np.float32
        assert part.obs.shape == part.next_obs.shape
        assert (part.timestep[part.episode_id != np.roll(part.episode_id, 1)] == 0).all()
    medium = minari.load_dataset("offirl/hopper/medium-v0").total_steps
    random = minari.load_dataset("offirl/hopper/random-v0").total_steps
    assert len(data.exploratory) == medium + random
    assert len(data.all()) == len(data.expert) + len(data.exploratory)


def _all_arrays(obj, seen=None):
    """Every numpy array reachable from an object's attributes."""
    seen = seen if seen is not None else set()
    if id(obj) in seen:
        return []
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return [obj]
    children = vars(obj).values() if hasattr(obj, "__dict__") else obj if isinstance(obj, (list, tuple)) else []
    return [a for child in children for a in _all_arrays(child, seen)]


def test_reward_rule_no_reward_anywhere_unless_declared(tiny_suite):
    task = get_task("hopper-mixed")
    data = load_offline_data(task, with_rewards=False)
    assert data.expert.reward is None and data.exploratory.reward is None and not data.has_rewards
    rewards = np.concatenate(
        [
            np.asarray(e.rewards, dtype=np.float32)
            for i in task.datasets
            for e in minari.load_dataset(i).iterate_episodes()
        ]
    )
    reward_values = set(np.round(rewards, 5))
    for array in _all_arrays(data):
        if array.ndim == 1 and array.dtype == np.float32 and len(array) > 50:
            overlap = len(set(np.round(array, 5)) & reward_values) / len(set(np.round(array, 5)))
            assert overlap < 0.5, "an array handed to the agent looks like the rewards"
    with_rewards = load_offline_data(task, with_rewards=True)
    assert with_rewards.has_rewards and with_rewards.exploratory.reward is not None


def test_recipes_are_read(tiny_suite):
    recipes = load_recipes()
    assert recipes["offirl/hopper/random-v0"].policy == "random"
    assert recipes["offirl/hopper/expert-v0"].episodes == TINY_EXPERT_EPISODES


def test_every_shipped_policy_dataset_builds_portably_and_is_recorded():
    """The shipped recipes' expert and medium datasets act in portable arithmetic, so that the manifest's sha256s
    can be rebuilt on any CPU, and every shipped dataset has a manifest entry."""
    recipes = load_recipes(SHIPPED_DATASETS_DIR)
    manifest = read_manifest(SHIPPED_DATASETS_DIR)
    assert {r.arithmetic for r in recipes.values() if r.policy != "random"} == {"portable"}
    assert set(recipes) <= set(manifest)


def _built_store(empty_store):
    from offirl_bench.cli import main

    make_tiny_recipe(empty_store / "datasets")
    assert main(["datasets", "build", "--env", "hopper"]) == 0
    return empty_store / "minari" / "offirl" / "hopper"


def test_a_tampered_cache_or_minari_file_is_noticed_end_to_end(empty_store, capsys):
    from minari.storage import get_dataset_path

    from offirl_bench.data import ARRAY_CACHE, dataset_checksums

    _built_store(empty_store)
    task = get_task("hopper-random")
    honest = load_offline_data(task).exploratory.action.copy()
    assert all(c["matches_manifest"] for c in dataset_checksums(task).values())
    cache = get_dataset_path("offirl/hopper/random-v0") / ARRAY_CACHE
    with np.load(cache) as blob:
        arrays = dict(blob)
    arrays["action"] = np.zeros_like(arrays["action"])
    with cache.open("wb") as f:
        np.savez(f, **arrays)
    assert np.array_equal(load_offline_data(task).exploratory.action, honest), "a zeroed cache is not trusted"
    hdf5 = get_dataset_path("offirl/hopper/random-v0") / "data" / "main_data.hdf5"
    stat = hdf5.stat()
    import h5py

    with h5py.File(hdf5, "r+") as f:
        f["episode_0"]["actions"][0, 0] = 0.123  # one number, written in place
    assert hdf5.stat().st_size == stat.st_size
    os.utime(hdf5, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # same size, same mtime
    from offirl_bench.cli import main

    capsys.readouterr()
    assert main(["datasets", "verify"]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and sum("ok" in line for line in lines) == 2
    assert "random-v0" in [line for line in lines if "ok" not in line][0]
    out = empty_store / "results"
    assert main(["eval", "--agent", "bc", "--task", "hopper-random", "--budget", "smoke", "--out", str(out)]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "random-v0" in warnings[0] and "will not rank" in warnings[0]


def test_a_build_that_collects_nothing_keeps_the_dataset(empty_store, capsys):
    from offirl_bench.cli import main

    _built_store(empty_store)
    before = dataset_sha256(minari.load_dataset("offirl/hopper/random-v0"))
    assert main(["datasets", "build", "--env", "hopper", "--kind", "random", "--steps", "0", "--force"]) == 2
    assert "at least 1" in capsys.readouterr().err
    assert dataset_sha256(minari.load_dataset("offirl/hopper/random-v0")) == before


def test_a_malformed_manifest_is_one_line(empty_store, capsys):
    from offirl_bench.cli import main

    make_tiny_recipe(empty_store / "datasets")
    (empty_store / "datasets" / "manifest.json").write_text("{not json")
    assert main(["datasets", "verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert "manifest" in err and len(err.splitlines()) == 1


def test_verify_checks_every_dataset_and_a_truncated_one_is_one_line(empty_store, capsys):
    from minari.storage import get_dataset_path

    from offirl_bench.cli import main

    _built_store(empty_store)
    hdf5 = get_dataset_path("offirl/hopper/medium-v0") / "data" / "main_data.hdf5"
    hdf5.write_bytes(hdf5.read_bytes()[:1000])
    capsys.readouterr()
    assert main(["datasets", "verify"]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "UNREADABLE" in lines[1] and lines[0].endswith("ok") and lines[2].endswith("ok")


SENTINEL = 7777.125
"""A reward no Hopper transition can have (exactly representable in float32 and float64)."""


def test_no_array_handed_to_an_agent_that_does_not_declare_it_carries_the_reward(empty_store):
    """Datasets whose every reward is a sentinel: only ``with_rewards=True`` may hand it out, anywhere."""
    import dataclasses

    from offirl_bench.dataset_builder import collect_episodes
    from offirl_bench.tasks import TaskSpec

    def act(obs):
        return np.zeros((len(obs), 3), dtype=np.float32)

    for kind, seed in (("expert", 1), ("medium", 2)):
        buffers = collect_episodes(act, "Hopper-v5", seed, episodes=12)
        buffers = [dataclasses.replace(b, rewards=np.full(len(b.rewards), SENTINEL)) for b in buffers]
        minari.create_dataset_from_buffers(
            dataset_id=f"sentinel/hopper/{kind}-v0",
            buffer=buffers,
            env="Hopper-v5",
            eval_env="Hopper-v5",
            algorithm_name="sentinel",
            description="sentinel rewards",
            author="tests",
            author_email="tests@example.org",
            code_permalink="https://example.org",
        )
    task = TaskSpec(
        id="sentinel",
        env_id="Hopper-v5",
        expert_dataset="sentinel/hopper/expert-v0",
        exploratory_datasets=("sentinel/hopper/medium-v0",),
        ref_min_score=0.0,
        ref_max_score=1.0,
    )
    hidden = load_offline_data(task, with_rewards=False)
    for part in (hidden.expert, hidden.exploratory):
        for f in dataclasses.fields(part):
            value = getattr(part, f.name)
            assert value is None or not np.isin(np.float32(SENTINEL), np.asarray(value, dtype=np.float32)).any(), f.name
    shown = load_offline_data(task, with_rewards=True)
    assert (shown.exploratory.reward == SENTINEL).all() and shown.has_rewards and not hidden.has_rewards
