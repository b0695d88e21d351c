"""Install the suite the way a user does: a wheel, into a fresh environment at the declared dependency floors,
then run it from an unrelated folder (package data, not the repository's files)."""

import json
import os
import re
import subprocess
import sys

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def floor_pins() -> list[str]:
    """Every dependency of ``pyproject.toml`` pinned to its declared floor (``name[extra]>=X`` -> ``==X``)."""
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = []
    for requirement in dependencies:
        if ";" in requirement:
            continue  # a marker for another Python
        match = re.match(r"^([A-Za-z0-9_.\-]+(?:\[[^\]]+\])?)>=([0-9.]+)", requirement)
        pins.append(f"{match.group(1)}=={match.group(2)}" if match else requirement)
    return pins


def test_every_floor_is_pinned_by_the_install_test():
    pins = floor_pins()
    assert "gymnasium[mujoco]==1.0" in pins and "minari[hdf5]==0.5" in pins and "torch==2.13" in pins


@pytest.mark.slow
def test_a_wheel_at_the_dependency_floors_builds_and_evaluates_from_another_folder(tmp_path):
    def run(*args, cwd=tmp_path, env=None):
        result = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        return result.stdout + result.stderr

    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp_path / "wheel", REPO)
    run(sys.executable, "-m", "venv", tmp_path / "venv")
    bin_dir = tmp_path / "venv" / "bin"
    (wheel,) = (tmp_path / "wheel").glob("offirl_bench-*.whl")
    install = run(bin_dir / "pip", "install", "-q", wheel, *floor_pins())
    assert "deprecat" not in install.lower()
    user = tmp_path / "somewhere-else"
    user.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OFFIRL_BENCH", "MINARI", "VIRTUAL_ENV"))}
    env |= {"MINARI_DATASETS_PATH": str(tmp_path / "minari"), "OFFIRL_BENCH_CACHE": str(tmp_path / "cache")}
    assert "hopper-mixed" in run(bin_dir / "offirl-bench", "tasks", cwd=user, env=env)
    datasets = [bin_dir / "offirl-bench", "datasets", "build", "--env", "hopper"]
    build = run(*datasets, "--kind", "medium", "--kind", "random", "--steps", "2000", cwd=user, env=env)
    build += run(*datasets, "--kind", "expert", "--steps", "10", cwd=user, env=env)  # the task's 10 episodes
    assert "offirl/hopper/random-v0" in build and "offirl/hopper/expert-v0: 10 episodes" in build
    assert "eval_env" not in build
    run(
        bin_dir / "offirl-bench",
        "eval",
        "--agent",
        "combo",
        "--task",
        "hopper-mixed",
        "--budget",
        "smoke",
        "--out",
        "results",
        cwd=user,
        env=env,
    )
    record = json.loads((user / "results" / "hopper-mixed" / "combo@smoke" / "seed-0.json").read_text())
    assert record["versions"]["gymnasium"] == "1.0.0" and record["versions"]["minari"] == "0.5.0"
    assert len(record["final"]["returns"]) == 10
