"""Fixtures: a temporary Minari store and a tiny suite (recipes, policies, datasets) made on the fly."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from offirl_bench.nn import SquashedGaussianActor, save_actor

TINY_STEPS = 1500
TINY_EXPERT_EPISODES = 14


def tiny_expert(obs_dim: int = 11, act_dim: int = 3) -> SquashedGaussianActor:
    """A policy made here that beats random on Hopper: near-zero torques (it stands ~140 steps, return ~130)."""
    torch.manual_seed(1)
    actor = SquashedGaussianActor(obs_dim, act_dim, 16, 2)
    last = actor.trunk[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.cat([torch.zeros(act_dim), torch.full((act_dim,), -3.0)]))
    return actor


def make_tiny_recipe(
    datasets_dir: Path, env: str = "hopper", env_id: str = "Hopper-v5", obs_dim: int = 11, act_dim: int = 3
) -> Path:
    """A recipe whose expert and medium are small actors made here (seeded), random is uniform."""
    policies = datasets_dir / "policies" / env
    policies.mkdir(parents=True, exist_ok=True)
    save_actor(tiny_expert(obs_dim, act_dim), policies / "expert.pt")
    torch.manual_seed(2)
    save_actor(SquashedGaussianActor(obs_dim, act_dim, 16, 2), policies / "medium.pt")
    recipe = {
        "env": env,
        "env_id": env_id,
        "datasets": {
            "expert": {"policy": f"policies/{env}/expert.pt", "episodes": TINY_EXPERT_EPISODES, "seed": 10},
            "medium": {"policy": f"policies/{env}/medium.pt", "steps": TINY_STEPS, "seed": 20},
            "random": {"policy": "random", "steps": TINY_STEPS, "seed": 30},
        },
    }
    (policies / "idle").mkdir(exist_ok=True)
    for kind in ("expert", "medium"):
        (policies / "idle" / f"{kind}.pt").write_bytes((policies / f"{kind}.pt").read_bytes())
    (policies / "idle" / "policies.json").write_text(
        json.dumps([{"name": kind, "file": f"{kind}.pt", "return": 0.0} for kind in ("expert", "medium")])
    )
    (datasets_dir / "recipes").mkdir(exist_ok=True)
    path = datasets_dir / "recipes" / f"{env}.json"
    path.write_text(json.dumps(recipe))
    return path


@pytest.fixture(scope="session")
def tiny_suite(tmp_path_factory):
    """A datasets folder with a tiny Hopper recipe and a Minari store with its datasets built.

    Session-wide: the environment variables point the suite at these folders
    for every test; tests that need a store of their own use ``empty_store``.
    """
    from offirl_bench.dataset_builder import build_env_datasets

    root = tmp_path_factory.mktemp("suite")
    saved = {k: os.environ.get(k) for k in ("MINARI_DATASETS_PATH", "OFFIRL_BENCH_DATASETS_DIR", "OFFIRL_BENCH_CACHE")}
    os.environ["OFFIRL_BENCH_CACHE"] = str(root / "cache")
    os.environ["MINARI_DATASETS_PATH"] = str(root / "minari")
    os.environ["OFFIRL_BENCH_DATASETS_DIR"] = str(root / "datasets")
    make_tiny_recipe(root / "datasets")
    entries = build_env_datasets("hopper")
    yield {"root": root, "datasets_dir": root / "datasets", "store": root / "minari", "entries": entries}
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


@pytest.fixture
def empty_store(tmp_path, monkeypatch):
    """A fresh, empty Minari store and datasets folder for one test."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("OFFIRL_BENCH_DATASETS_DIR", str(tmp_path / "datasets"))
    monkeypatch.setenv("OFFIRL_BENCH_CACHE", str(tmp_path / "cache"))
    (tmp_path / "datasets").mkdir()
    return tmp_path


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
