"""Sweeps: the smoke grid on the local backend (interrupted, then finished), the same grid on Ray, grid files."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offirl_bench.cli import main
from offirl_bench.errors import UserError
from offirl_bench.sweep import SweepRun, expand_grid, first_failure_line, read_grid, run_sweep

GRID = ["--agents", "bc", "combo", "--tasks", "hopper-mixed", "hopper-medium", "--seeds", "0", "1", "--budget", "smoke"]
REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.xdist_group("sweep")  # one worker: the sweeps share a module fixture and start Ray clusters


def sweep_command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "offirl_bench.cli", "sweep", *GRID, "--out", str(out), *extra]


def scores(out: Path) -> dict[str, list[float]]:
    return {
        str(p.relative_to(out)): json.loads(p.read_text())["final"]["returns"] for p in sorted(out.rglob("seed-*.json"))
    }


@pytest.fixture(scope="module")
def local_sweep(tiny_suite, tmp_path_factory):
    """The smoke grid on the local backend: interrupted with Ctrl-C after the first record, then run again."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    first = subprocess.Popen(
        sweep_command(out, "--workers", "1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    deadline = time.time() + 300
    while not list(out.rglob("seed-*.json")) and time.time() < deadline and first.poll() is None:
        time.sleep(0.2)
    os.killpg(first.pid, signal.SIGINT)
    interrupted_output = first.communicate(timeout=120)[0]
    kept = scores(out)
    second = subprocess.run(sweep_command(out, "--workers", "2"), capture_output=True, text=True, timeout=600)
    return {
        "out": out,
        "first": (first.returncode, interrupted_output),
        "kept": kept,
        "second": (second.returncode, second.stdout + second.stderr),
    }


def test_an_interrupted_sweep_keeps_its_records_and_a_rerun_finishes_only_the_rest(local_sweep):
    code, output = local_sweep["first"]
    assert code == 130 and "interrupted" in output
    assert 1 <= len(local_sweep["kept"]) < 8
    code, output = local_sweep["second"]
    assert code == 0, output
    assert f"{len(local_sweep['kept'])} skipped" in output and f"{8 - len(local_sweep['kept'])} done" in output
    final = scores(local_sweep["out"])
    assert len(final) == 8
    assert all(final[name] == returns for name, returns in local_sweep["kept"].items())


def test_a_sweep_killed_outright_takes_its_workers_with_it_and_a_rerun_finishes(tiny_suite, tmp_path):
    grid = ["--agents", "bc", "combo", "--tasks", "hopper-mixed", "--seeds", "0", "--budget", "smoke"]
    command = [sys.executable, "-m", "offirl_bench.cli", "sweep", *grid, "--out", str(tmp_path), "--workers", "1"]
    sweep = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while not list(tmp_path.rglob("seed-*.json")) and time.time() < deadline:
        time.sleep(0.1)
    while not (tmp_path / "hopper-mixed" / "combo@smoke" / "seed-0").exists() and time.time() < deadline:
        time.sleep(0.1)
    os.killpg(sweep.pid, signal.SIGKILL)
    sweep.wait()
    lock = tmp_path / "hopper-mixed" / "combo@smoke" / "seed-0" / "run.lock"
    while lock.exists() and time.time() < deadline:  # the orphaned worker was interrupted and let go
        time.sleep(0.1)
    assert not lock.exists()
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert "1 done, 1 skipped, 0 failed" in rerun.stdout


def test_dry_run_lists_the_grid_and_what_is_done(local_sweep, capsys):
    assert main(["sweep", *GRID, "--out", str(local_sweep["out"]), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("done ") == 8 and "8 runs" in out


def test_the_published_grid_file_lists_its_runs(capsys):
    assert (
        main(["sweep", "--grid", str(REPO / "leaderboard" / "grid.toml"), "--out", "leaderboard/results", "--dry-run"])
        == 0
    )
    out = capsys.readouterr().out
    assert "cameron hopper-mixed seed 2 f_D=0" in out and "combo hopper-random seed 0" in out


def test_a_failed_run_does_not_stop_the_others(tiny_suite, tmp_path):
    broken = tmp_path / "broken.py"
    broken.write_text(
        "class Broken:\n    def fit(self, data, *, logger):\n        raise RuntimeError('boom')\n"
        "    def act(self, obs):\n        return obs[:, :3]\n"
    )
    runs = [SweepRun(f"{broken}:Broken", "hopper-mixed", 0, "smoke"), SweepRun("bc", "hopper-mixed", 0, "smoke")]
    report = run_sweep(runs, tmp_path / "out", workers=1, say=lambda line: None)
    assert [o.status for o in report.outcomes] == ["failed", "done"]
    assert report.outcomes[0].detail == "RuntimeError: boom"


def test_a_grid_with_a_bad_run_is_refused_before_any_run_starts(tiny_suite, tmp_path):
    runs = [SweepRun("bc", "hopper-mixed", 0, "smoke"), SweepRun("bc", "hopper-mixed", 0, "smoke", ("updates=-1",))]
    with pytest.raises(UserError, match="updates"):
        run_sweep(runs, tmp_path, workers=1, say=lambda line: None)
    assert not list(tmp_path.rglob("*.json"))


def test_grid_files_are_checked(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text('seeds = [0, 1]\n[[runs]]\nagents = ["bc"]\ntasks = ["hopper-mixed"]\nset = ["lr=0.01"]\n')
    assert read_grid(grid) == expand_grid(["bc"], ["hopper-mixed"], [0, 1], "standard", ("lr=0.01",))
    grid.write_text('[[runs]]\nagents = ["bc"]\ntask = ["hopper-mixed"]\n')
    with pytest.raises(Exception, match="needs agents and tasks"):
        read_grid(grid)


def test_the_failure_line_is_the_suites_error_else_the_last_line():
    assert first_failure_line("a\noffirl-bench: error: bad\nb\n") == "offirl-bench: error: bad"
    assert first_failure_line("Traceback\n  File x\nValueError: y\n") == "ValueError: y"


@pytest.mark.slow
def test_the_same_grid_on_a_ray_cluster_gives_the_same_records(local_sweep, tmp_path):
    pytest.importorskip("ray")
    port = "6390"
    ray = [sys.executable, "-m", "ray.scripts.scripts"]
    # a throwaway cluster on loopback: Ray 2.61 and later refuse `ray start` without an auth token unless told
    # the network is trusted (older releases ignore the variable)
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    subprocess.run(
        [
            *ray,
            "start",
            "--head",
            f"--port={port}",
            "--node-ip-address=127.0.0.1",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
        ],
        check=True,
        capture_output=True,
        env=env,
    )
    try:
        result = subprocess.run(
            sweep_command(tmp_path, "--workers", "2", "--backend", "ray", "--address", f"127.0.0.1:{port}"),
            capture_output=True,
            text=True,
            timeout=900,
            env=env,
        )
    finally:
        subprocess.run([*ray, "stop", "--force"], capture_output=True, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "8 done" in result.stdout
    assert scores(tmp_path) == scores(local_sweep["out"])
