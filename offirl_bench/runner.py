"""One benchmark run: task, data, agent, offline training, evaluation, run record."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from offirl_bench.agents import (
    config_class,
    has_cost,
    make_agent,
    registered_agents,
    resolve_agent,
    uses_true_reward,
    what_it_lacks,
)
from offirl_bench.config import config_identity, make_config
from offirl_bench.data import dataset_checksums, load_offline_data, task_reference_scores
from offirl_bench.errors import UserError
from offirl_bench.evaluate import evaluate
from offirl_bench.logger import Logger, read_metrics
from offirl_bench.nn import resolve_device
from offirl_bench.results import (
    DEFAULT_RESULTS_DIR,
    SCHEMA_VERSION,
    check_publishable,
    finite_or_none,
    machine_facts,
    package_versions,
    path_safe,
    record_path,
    record_problem,
    run_label,
    write_record,
)
from offirl_bench.reward_quality import reward_quality
from offirl_bench.tasks import env_family, get_task


@dataclass
class RunRequest:
    """What ``offirl-bench eval`` was asked to do, for one seed."""

    agent: str
    task: str
    seed: int = 0
    budget: str = "standard"
    overrides: list[str] = field(default_factory=list)
    out_dir: Path = DEFAULT_RESULTS_DIR
    device: str = "auto"
    resume: bool = False
    overwrite: bool = False
    tensorboard: bool = False
    quiet: bool = False
    use_cache: bool = True
    eval_every: int | None = None
    """Learner updates between learning-curve points; ``None`` takes the config's ``eval_every`` (0: no curve)."""


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@dataclass(frozen=True)
class RunPlan:
    """A request resolved and checked before any work: the task, the agent class, its config, the config's
    identity (the fields that differ from the budget), the row label and where the record goes."""

    task: object
    agent_cls: type
    config: object
    identity: dict
    label: str
    path: Path
    eval_every: int


def plan(request: RunRequest) -> RunPlan:
    """Resolve a request's task, agent and config (each a one-line error when wrong) and its record's path."""
    task = get_task(request.task)
    agent_cls = resolve_agent(request.agent)
    config = task_config(agent_cls, task, request.budget, request.overrides)
    identity = config_identity(config, request.budget, env_family(task.env_id))
    label = run_label(agent_name(request.agent), request.budget, identity)
    path = record_path(request.out_dir, task.id, label, request.seed)
    return RunPlan(task, agent_cls, config, identity, label, path, curve_interval(request, config))


def task_config(agent_cls: type, task, budget: str = "standard", overrides: list[str] | None = None):
    """The agent's config for ``task``: the budget, with its values for the task's environment family, plus
    ``key=value`` overrides."""
    return make_config(config_class(agent_cls), budget, overrides, env_family(task.env_id))


def run(request: RunRequest) -> tuple[Path, dict]:
    """Train and evaluate one agent on one task with one seed; returns the record's path and the record.

    Everything a request names is checked before any work; a second run of the same record refuses while the
    first is alive; a run that fails after training keeps its checkpoint and weights and writes
    ``failed-seed-<n>.json`` beside where its record would have gone.
    """
    planned = plan(request)
    check_publishable(request.out_dir)
    path = planned.path
    if path.exists() and not request.overwrite:
        if not request.resume:
            raise UserError(f"{path} exists; pass --overwrite to replace it (--resume skips finished runs)")
        _say(request, f"{path} is finished; --resume leaves it as it is")
        return path, json.loads(path.read_text())
    with run_lock(path.with_suffix("")):
        return path, _train_and_evaluate(request, planned)


def _train_and_evaluate(request: RunRequest, planned: RunPlan) -> dict:
    task, agent_cls, config = planned.task, planned.agent_cls, planned.config
    run_dir = planned.path.with_suffix("")
    device = resolve_device(request.device)
    seed_everything(request.seed)
    true_reward = uses_true_reward(agent_cls)
    _say(request, f"loading the datasets of {task.id}: {', '.join(task.datasets)}")
    data = load_offline_data(task, with_rewards=true_reward)
    checksums = dataset_checksums(task)
    for dataset_id in (d for d, checksum in checksums.items() if checksum["matches_manifest"] is False):
        _say(
            request,
            f"warning: {dataset_id} is not the manifest's build (see `offirl-bench datasets verify`), so "
            "the leaderboard will not rank this run",
        )
    ref_min, ref_max = task_reference_scores(task)
    logger = Logger(
        run_dir,
        resume=request.resume,
        tensorboard=request.tensorboard,
        quiet=request.quiet,
        use_cache=request.use_cache,
    )
    agent = make_agent(agent_cls, config, request.seed, str(device))
    if what_it_lacks(agent_cls):
        _say(request, f"note: {request.agent} has {'; '.join(what_it_lacks(agent_cls))}")
    cost_fn = agent.cost if has_cost(agent) else None

    def evaluate_policy() -> dict:
        point = {}
        for prefix, act in curve_policies(agent).items():
            with isolated_rng():
                result = evaluate(act, task.env_id, task.env_kwargs, task.protocol, ref_min, ref_max, cost_fn)
            point.update({prefix + k: v for k, v in result.items() if k in CURVE_KEYS})
        estimates = getattr(agent, "curve_estimates", None)
        if callable(estimates):
            with isolated_rng():
                point.update(estimates())
        return point

    logger.watch(evaluate_policy, planned.eval_every)
    versions = package_versions()  # the code as it was imported, not as the tree is when training ends
    machine = machine_facts()
    started = time.perf_counter()
    try:
        agent.fit(data, logger=logger)
    except SystemExit as exc:
        raise UserError(f"{request.agent}'s fit() called sys.exit({exc.code!r}); the run has no record") from None
    except UserError as exc:  # a curve point found act() broken, say: the checkpoint is kept
        raise UserError(f"{request.agent}: {exc}") from exc
    finally:
        logger.close()
    record = {
        "schema_version": SCHEMA_VERSION,
        "agent": agent_name(request.agent),
        "agent_spec": request.agent,
        "label": planned.label,
        "task": task.id,
        "seed": request.seed,
        "budget": request.budget,
        "config": dataclasses.asdict(config),
        "config_identity": planned.identity,
        "uses_true_reward": true_reward,
        "env_id": task.env_id,
        "datasets": checksums,
        "reference_scores": {"ref_min_score": ref_min, "ref_max_score": ref_max},
        "protocol": dataclasses.asdict(task.protocol),
        "train_s": logger.train_s(),
        "device": str(device),
        "versions": versions,
        "machine": machine,
    }
    try:
        if callable(getattr(agent, "save", None)):
            agent.save(run_dir / "agent.pt")
        _say(request, f"evaluating on {task.env_id}: {task.protocol.episodes} episodes")
        record["final"] = evaluate(agent.act, task.env_id, task.env_kwargs, task.protocol, ref_min, ref_max, cost_fn)
        curve = learning_curve(run_dir)
        record["curve"] = curve
        record["best"] = max(curve, key=lambda point: point["normalized_score"]) if curve else None
        record["reward_quality"] = reward_quality(agent.cost, task) if has_cost(agent) else None
        record["extras"] = getattr(agent, "run_extras", lambda: {})()
        record["wall_s"] = time.perf_counter() - started
        problem = record_problem(finite_or_none(record))
        if problem is not None:
            raise ValueError(f"the run record is not valid: {problem}")
    except Exception as exc:
        failed = planned.path.with_name(f"failed-{planned.path.name}")
        write_record(failed, {**record, "status": "failed", "error": f"{type(exc).__name__}: {exc}"})
        message = exc if isinstance(exc, UserError) else f"{type(exc).__name__}: {exc}"
        raise UserError(f"{request.agent} failed after training ({message}); what it had is in {failed}") from exc
    write_record(planned.path, record)
    return record


@contextmanager
def run_lock(run_dir: Path):
    """Hold ``run_dir/run.lock`` (with this process's id) for the duration: a second run of the same record
    refuses at once while the first is alive, and takes a dead one's lock over."""
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / "run.lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            holder = _lock_holder(lock)
            if holder is not None and holder != os.getpid() and _alive(holder):
                raise UserError(f"{run_dir} is being run by process {holder}; wait for it, or stop it") from None
            lock.unlink(missing_ok=True)
    else:
        raise UserError(f"cannot take the lock {lock}")
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _lock_holder(lock: Path) -> int | None:
    try:
        return int(lock.read_text().strip())
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


CURVE_KEYS = ("mean_return", "normalized_score", "mean_length", "mean_cost", "cost_saturation")
"""What a learning-curve point keeps of an evaluation."""


def curve_policies(agent) -> dict:
    """The policies a curve point scores, by the prefix of their keys: ``act`` under no prefix, then each of the
    agent's optional ``curve_policies()`` (``{name: act}``, e.g. the raw actor of an agent that acts with an
    average of it) under ``<name>_``."""
    extra = getattr(agent, "curve_policies", None)
    named = extra() if callable(extra) else {}
    return {"": agent.act, **{f"{name}_": act for name, act in named.items()}}


def curve_interval(request: RunRequest, config) -> int:
    """Learner updates between curve points: the request's, else the config's ``eval_every``, else 0 (none)."""
    every = request.eval_every if request.eval_every is not None else getattr(config, "eval_every", 0)
    if not isinstance(every, int) or every < 0:
        raise UserError(f"eval_every must be a whole number >= 0, got {every!r}")
    return every


def learning_curve(run_dir: Path) -> list[dict]:
    """The run's curve points, ``{updates, mean_return, normalized_score, ...}`` (every column the curve's rows
    have) in update order."""
    return [
        {"updates": row["step"], **{k: v for k, v in row.items() if k != "step"}}
        for row in read_metrics(run_dir, "curve")
    ]


@contextmanager
def isolated_rng():
    """Python's, NumPy's and torch's global generators restored afterwards, so that evaluating the policy in the
    middle of training leaves the training stream exactly as it was."""
    python_state, numpy_state = random.getstate(), np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        try:
            yield
        finally:
            random.setstate(python_state)
            np.random.set_state(numpy_state)


def agent_name(spec: str) -> str:
    """A short name for an agent spec: the entry-point name, or the class name of a path (with its file or
    module's name in front when a registered agent has that name, so that the two never share a row)."""
    if ":" not in spec:
        return spec
    target, _, class_name = spec.rpartition(":")
    name = class_name.lower()
    if name in registered_agents():
        name = f"{Path(target).stem if target.endswith('.py') else target}.{class_name}".lower()
    return path_safe(name)


def _say(request: RunRequest, line: str) -> None:
    if not request.quiet:
        print(f"offirl-bench: {line}", file=sys.stderr)
