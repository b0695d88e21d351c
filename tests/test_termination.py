"""The termination rules agree with the real environments on every transition of the data."""

import os

import minari
import numpy as np
import pytest
import torch

from baselines.termination import termination_fn
from offirl_bench.dataset_builder import collect_episodes, policy_act_fn

ENVS = ["Hopper-v5", "HalfCheetah-v5", "Ant-v5"]


def check_episodes(env_id: str, episodes) -> int:
    rule = termination_fn(env_id)
    checked = 0
    for episode in episodes:
        next_obs = torch.as_tensor(np.asarray(episode.observations[1:], dtype=np.float64))
        assert np.array_equal(rule(next_obs).numpy(), np.asarray(episode.terminations, dtype=bool))
        checked += len(next_obs)
    return checked


@pytest.mark.parametrize("env_id", ENVS)
def test_rule_matches_random_episodes(env_id, tmp_path):
    act = policy_act_fn("random", env_id, tmp_path, deterministic=False, seed=0)
    episodes = collect_episodes(act, env_id, seed=0, steps=3000, num_envs=4)
    assert check_episodes(env_id, episodes) >= 3000
    if env_id == "Hopper-v5":
        assert sum(e.terminations[-1] for e in episodes) > 10, "random Hopper episodes end by falling"


@pytest.mark.slow
@pytest.mark.parametrize(
    "dataset_id",
    [f"offirl/{e}/{k}-v0" for e in ("hopper", "halfcheetah", "ant") for k in ("expert", "medium", "random")],
)
def test_rule_matches_the_full_datasets(dataset_id, monkeypatch):
    """On the suite's own datasets in a Minari store named by ``OFFIRL_BENCH_FULL_STORE`` (skipped where not built)."""
    store = os.environ.get("OFFIRL_BENCH_FULL_STORE")
    if not store:
        pytest.skip("set OFFIRL_BENCH_FULL_STORE to the Minari store holding the full datasets")
    monkeypatch.setenv("MINARI_DATASETS_PATH", store)
    if dataset_id not in minari.list_local_datasets():
        pytest.skip(f"{dataset_id} is not built in {store}")
    dataset = minari.load_dataset(dataset_id)
    assert check_episodes(dataset.spec.env_spec.id, dataset.iterate_episodes()) == dataset.total_steps
