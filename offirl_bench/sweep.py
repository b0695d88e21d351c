"""Sweeps: a grid of (agent, task, seed, overrides) runs, each an ``offirl-bench eval`` process of its own.

The local backend runs at most ``workers`` processes at a time on this machine; the Ray backend sends the same
processes to a Ray cluster as tasks of ``num_cpus`` each and brings every run's files back to ``out`` on the
machine that started the sweep. Either way a run whose record exists is skipped, a run with a checkpoint resumes
from it (every run is started with ``--resume``), a failed run does not stop the others, and Ctrl-C stops the
workers, leaving every finished record and every checkpoint in place.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from offirl_bench.errors import UserError
from offirl_bench.results import check_publishable, write_file_atomically

FORWARDED_ENV = ("MINARI_DATASETS_PATH", "OFFIRL_BENCH_DATASETS_DIR", "OFFIRL_BENCH_CACHE")
"""Environment variables a run needs on whichever machine it runs (where the datasets and caches are)."""


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep."""

    agent: str
    task: str
    seed: int
    budget: str = "standard"
    overrides: tuple[str, ...] = ()

    def describe(self) -> str:
        """``agent task seed N [k=v ...]`` for progress lines."""
        extra = f" {' '.join(self.overrides)}" if self.overrides else ""
        return f"{self.agent} {self.task} seed {self.seed}{extra}"

    def eval_args(self, out_dir: Path, threads: int) -> list[str]:
        """The ``offirl-bench eval`` arguments of this run."""
        args = [
            "eval",
            "--agent",
            self.agent,
            "--task",
            self.task,
            "--seed",
            str(self.seed),
            "--budget",
            self.budget,
            "--out",
            str(out_dir),
            "--resume",
            "--threads",
            str(threads),
        ]
        return args + (["--set", *self.overrides] if self.overrides else [])


@dataclass
class RunOutcome:
    """How one run of a sweep ended: ``done``, ``skipped`` or ``failed`` (with the failure's first line)."""

    run: SweepRun
    status: str
    detail: str = ""
    seconds: float = 0.0


@dataclass
class SweepReport:
    """Every run's outcome, in grid order."""

    outcomes: list[RunOutcome] = field(default_factory=list)
    interrupted: bool = False

    @property
    def failed(self) -> list[RunOutcome]:
        """The runs that failed."""
        return [o for o in self.outcomes if o.status == "failed"]

    def table(self) -> str:
        """One line per run, then the counts."""
        lines = [
            f"{'status':<8} {'seconds':>8}  run",
            *[
                f"{o.status:<8} {o.seconds:>8.0f}  {o.run.describe()}" + (f"  ({o.detail})" if o.detail else "")
                for o in self.outcomes
            ],
        ]
        counts = {s: sum(o.status == s for o in self.outcomes) for s in ("done", "skipped", "failed")}
        lines.append(", ".join(f"{n} {s}" for s, n in counts.items()) + (" (interrupted)" if self.interrupted else ""))
        return "\n".join(lines)


def expand_grid(
    agents: list[str], tasks: list[str], seeds: list[int], budget: str = "standard", overrides: tuple[str, ...] = ()
) -> list[SweepRun]:
    """Every (agent, task, seed), agents outermost."""
    return [
        SweepRun(agent, task, seed, budget, tuple(overrides)) for agent in agents for task in tasks for seed in seeds
    ]


def read_grid(path: Path) -> list[SweepRun]:
    """The runs of a grid file (TOML): top-level ``budget`` and ``seeds`` as defaults, then ``[[runs]]`` tables
    with ``agents``, ``tasks`` and optionally ``seeds``, ``budget`` and ``set`` (a list of ``key=value``)."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    try:
        grid = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise UserError(f"cannot read grid {path}: {exc}") from None
    runs = []
    for index, block in enumerate(grid.get("runs", [])):
        unknown = set(block) - {"agents", "tasks", "seeds", "budget", "set"}
        if unknown or "agents" not in block or "tasks" not in block:
            raise UserError(
                f"grid {path}: [[runs]] #{index + 1} needs agents and tasks and takes only seeds, "
                f"budget and set (got {', '.join(sorted(block))})"
            )
        runs += expand_grid(
            block["agents"],
            block["tasks"],
            block.get("seeds", grid.get("seeds", [0])),
            block.get("budget", grid.get("budget", "standard")),
            tuple(block.get("set", ())),
        )
    if not runs:
        raise UserError(f"grid {path} has no [[runs]]")
    return runs


def record_of(run: SweepRun, out_dir: Path) -> Path:
    """Where ``run``'s record goes (its task, agent and overrides checked, each a one-line error when wrong)."""
    from offirl_bench.runner import RunRequest, plan

    return plan(
        RunRequest(
            agent=run.agent,
            task=run.task,
            seed=run.seed,
            budget=run.budget,
            overrides=list(run.overrides),
            out_dir=out_dir,
        )
    ).path


def run_sweep(
    runs: list[SweepRun],
    out_dir: Path,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    threads: int = 1,
    say=print,
) -> SweepReport:
    """Run every run of the grid whose record is missing; returns the outcomes (see the module's docstring)."""
    if workers < 1 or threads < 1:
        raise UserError("--workers and --threads must be at least 1")
    check_publishable(out_dir)
    records = {run: record_of(run, out_dir) for run in runs}
    report = SweepReport()
    outcomes = {run: RunOutcome(run, "skipped", "record exists") for run in runs if records[run].exists()}
    todo = [run for run in runs if run not in outcomes]
    say(f"sweep: {len(runs)} runs, {len(outcomes)} with records, {len(todo)} to run on {backend} ({workers} at a time)")
    execute = _run_local if backend == "local" else _run_on_ray
    try:
        for outcome in execute(todo, records, out_dir, workers, threads, address, say):
            outcomes[outcome.run] = outcome
    except KeyboardInterrupt:
        report.interrupted = True
    report.outcomes = [outcomes.get(run, RunOutcome(run, "failed", "interrupted")) for run in runs]
    return report


def _log_path(record: Path) -> Path:
    return record.with_suffix("") / "eval.log"


def _child_env() -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def _run_local(todo, records, out_dir, workers, threads, address, say):
    """Yield outcomes as the processes end, at most ``workers`` at a time."""
    queue, running = list(todo), {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                run = queue.pop(0)
                running[run] = _start_local(run, records[run], out_dir, threads, say)
            time.sleep(0.2)
            for run, (process, started) in list(running.items()):
                if process.poll() is not None:
                    del running[run]
                    yield _finish(run, process.returncode, _log_path(records[run]), started, say)
    except KeyboardInterrupt:
        _stop(running.values(), say)
        raise


def _start_local(run: SweepRun, record: Path, out_dir: Path, threads: int, say):
    log = _log_path(record)
    log.parent.mkdir(parents=True, exist_ok=True)
    say(f"start    {run.describe()}")
    with log.open("w") as handle:
        process = subprocess.Popen(
            [sys.executable, "-m", "offirl_bench.cli", *run.eval_args(out_dir, threads)],
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=_child_env(),
            start_new_session=True,
            preexec_fn=_interrupt_when_the_sweep_dies,
        )
    return process, time.perf_counter()


def _interrupt_when_the_sweep_dies() -> None:
    """In a worker, before it starts: ask Linux to send it SIGINT if the sweep dies (even by SIGKILL), so that it
    stops as on Ctrl-C, keeping its checkpoint, instead of running on unseen. Elsewhere, nothing."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGINT)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _stop(running, say) -> None:
    """Ctrl-C: interrupt every worker (each keeps its checkpoint), then wait for them."""
    say("sweep: interrupted; stopping the workers (checkpoints and finished records are kept)")
    for process, _ in running:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
    for process, _ in running:
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)


def _finish(run: SweepRun, returncode: int, log: Path, started: float, say) -> RunOutcome:
    seconds = time.perf_counter() - started
    if returncode == 0:
        outcome = RunOutcome(run, "done", seconds=seconds)
    else:
        outcome = RunOutcome(run, "failed", first_failure_line(log.read_text() if log.exists() else ""), seconds)
    say(
        f"{outcome.status:<8} {run.describe()}"
        + (f": {outcome.detail}" if outcome.detail else "")
        + f" ({seconds:.0f} s)"
    )
    return outcome


def first_failure_line(log: str) -> str:
    """The line that says why a run failed: the suite's one-line error, else the last line (a traceback's
    exception), else the exit code's absence of words."""
    lines = [line.strip() for line in log.replace("\r", "\n").splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("offirl-bench: error:")]
    return errors[0] if errors else (lines[-1] if lines else "no output")


# --- Ray ---------------------------------------------------------------------------------------------------------


def _run_on_ray(todo, records, out_dir, workers, threads, address, say):
    """Yield outcomes as Ray tasks end, at most ``workers`` in flight."""
    try:
        import ray
    except ImportError:
        raise UserError("--backend ray needs Ray: pip install 'offirl-bench[ray]'") from None
    ray.init(
        address=address,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}},
    )
    remote = ray.remote(num_cpus=threads)(run_in_folder)
    queue, running = list(todo), {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                run = queue.pop(0)
                say(f"start    {run.describe()} (ray)")
                run_dir = records[run].with_suffix("")
                ref = remote.remote(run.eval_args(Path("."), threads), _run_files(out_dir, run_dir))
                running[ref] = (run, time.perf_counter())
            ready, _ = ray.wait(list(running), num_returns=1)
            run, started = running.pop(ready[0])
            returncode, log, files = ray.get(ready[0])
            for relative, blob in files.items():
                write_file_atomically(Path(out_dir) / relative, blob)
            write_file_atomically(_log_path(records[run]), log)
            yield _finish(run, returncode, _log_path(records[run]), started, say)
    except KeyboardInterrupt:
        say("sweep: interrupted; cancelling the Ray tasks (finished records are kept)")
        for ref in running:
            ray.cancel(ref)
        raise
    finally:
        ray.shutdown()


def _run_files(out_dir: Path, run_dir: Path) -> dict[str, bytes]:
    """The files of a run folder (its checkpoint and metrics, to resume from), relative to ``out_dir``."""
    if not run_dir.exists():
        return {}
    return {str(p.relative_to(out_dir)): p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}


def run_in_folder(eval_args: list[str], files: dict[str, bytes]) -> tuple[int, bytes, dict[str, bytes]]:
    """Run one ``offirl-bench eval`` in a temporary folder seeded with ``files`` (``eval_args`` name ``--out .``):
    its exit code, its output, and every file it left there, relative to the folder (what a Ray task sends back)."""
    with tempfile.TemporaryDirectory(prefix="offirl-sweep-") as folder:
        root = Path(folder)
        for relative, blob in files.items():
            (root / relative).parent.mkdir(parents=True, exist_ok=True)
            (root / relative).write_bytes(blob)
        process = subprocess.run(
            [sys.executable, "-m", "offirl_bench.cli", *eval_args],
            cwd=root,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=_child_env(),
        )
        out = {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}
    return process.returncode, process.stdout, out
