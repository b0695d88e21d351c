"""Slow end-to-end runs on the real environment: behaviour policy, datasets, agents, leaderboard."""

import csv
import json

import minari
import pytest

from offirl_bench.behaviour import read_curve
from offirl_bench.cli import main


@pytest.mark.slow
def test_train_pick_build_evaluate(empty_store, capsys):
    """The whole pipeline a maintainer runs, at a tiny size: SAC, picks, datasets, verify, runs, leaderboard."""
    workdir = empty_store / "sac"
    args = [
        "datasets",
        "train-policy",
        "--env",
        "hopper",
        "--total-steps",
        "1200",
        "--start-steps",
        "400",
        "--eval-every",
        "400",
        "--workdir",
        str(workdir),
    ]
    assert main(args) == 0
    longer = [*args[:5], "2000", *args[6:], "--resume"]
    assert main(longer) == 0
    assert [row["step"] for row in read_curve(workdir / "curve.csv")] == [400, 800, 1200, 1600, 2000]
    assert main(["datasets", "pick-policies", "--env", "hopper", "--workdir", str(workdir)]) == 0
    datasets_dir = empty_store / "datasets"
    assert (datasets_dir / "policies" / "hopper" / "curve.png").exists()
    assert main(["idle-mmd", "--task", "hopper-mixed", "--pick-from", str(workdir)]) == 0
    assert len(json.loads((datasets_dir / "policies" / "hopper" / "idle" / "policies.json").read_text())) == 3
    recipe = json.loads((datasets_dir / "recipes" / "hopper.json").read_text())
    recipe["datasets"]["expert"]["episodes"] = 12
    recipe["datasets"]["medium"]["steps"] = recipe["datasets"]["random"]["steps"] = 1500
    (datasets_dir / "recipes" / "hopper.json").write_text(json.dumps(recipe))
    assert main(["datasets", "build", "--env", "hopper"]) == 0
    assert main(["datasets", "verify"]) == 0
    assert {"offirl/hopper/expert-v0", "offirl/hopper/medium-v0", "offirl/hopper/random-v0"} <= set(
        minari.list_local_datasets()
    )
    experiment = ["idle-mmd", "--task", "hopper-mixed", "--discount", "0.9", "--generator-loss", "weighted_mle"]
    small = ["--updates", "2", "--eval-every", "1", "--starts", "4", "--set", "sample_by=resampling"]
    assert main([*experiment, *small, "--out", str(empty_store / "idle-mmd")]) == 0
    with (empty_store / "idle-mmd" / "hopper-mixed.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 3 and {row["sample_by"] for row in rows} == {"resampling"}
    assert (empty_store / "idle-mmd" / "hopper-mixed.png").exists()
    for agent in ("bc", "combo", "oril", "tgr", "cameron"):
        assert (
            main(
                [
                    "eval",
                    "--agent",
                    agent,
                    "--task",
                    "hopper-mixed",
                    "--budget",
                    "smoke",
                    "--out",
                    str(empty_store / "results"),
                ]
            )
            == 0
        )
    assert main(["leaderboard", "--results", str(empty_store / "results"), "--out", str(empty_store / "board")]) == 0
    board = (empty_store / "board" / "LEADERBOARD.md").read_text()
    assert "combo@smoke †" in board and "Learned reward quality" in board


@pytest.mark.slow
def test_verify_flags_a_drifted_dataset(empty_store, capsys):
    from conftest import make_tiny_recipe

    make_tiny_recipe(empty_store / "datasets")
    assert main(["datasets", "build", "--env", "hopper"]) == 0
    manifest_path = empty_store / "datasets" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["offirl/hopper/random-v0"]["sha256"] = "0" * 64
    manifest_path.write_text(json.dumps(manifest))
    capsys.readouterr()
    assert main(["datasets", "verify"]) == 1
    out = capsys.readouterr().out
    assert "offirl/hopper/random-v0: MISMATCH" in out and "offirl/hopper/medium-v0: ok" in out
