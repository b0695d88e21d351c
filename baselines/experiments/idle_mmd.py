"""``offirl-bench idle-mmd``: the paper's Idle experiment (Section 6.1).

For several behaviour policies and discounts, Idle is trained on a task's data
and the maximum mean discrepancy between its generated future pairs
``(s+, a+) ~ G(s)`` and real on-policy ones is tracked over updates. Ground
truth: the MuJoCo state is set from ``s``, the policy runs in the real
environment, and the pair at a time drawn from a geometric distribution of
parameter ``1 - g`` (``t >= 1``) is kept; an episode that ends before that time
gives its last pair. The reference level is the MMD between two independent
real sample sets from the same start states. Features are standardised by the
data's standard deviations before the RBF kernel ``exp(-||x - y||^2 / d)``; under ``--set state_dims=N`` the
kernel reads, as Idle does, only the first ``N`` state dimensions and the action. The ``mmd`` column is that of
:meth:`Idle.generate`'s pairs: G's by default, E's resampling (from a fresh pool each draw) under
``--set sample_by=resampling``; the ``sample_by`` column says which.

Three baselines make the generator's MMD readable (all measured against the same truth):

- ``marginal_mmd``: pairs drawn uniformly from ``D``, what no learning at all gives (the mean over
  :data:`MARGINAL_DRAWS` independent draws, since it is the yardstick of the targets);
- ``successor_mmd``: the data's next state after each start state, with the policy's action there, what a
  model that ignores the discount gives (the occupancy of ``g = 0``);
- ``resampled_mmd``: for each start state, one pair resampled from a pool drawn from ``D`` with probabilities
  proportional to E's odds ``E / (1 - E)`` (self-normalised importance resampling). It uses E alone, so it
  separates E's error from G's: a good E with a poor G shows a low ``resampled_mmd`` and a high ``mmd``.

One more column shows how close the pairs of ``D`` come to the policy's futures: ``nearest_data_mmd``, for each
real future pair its nearest pair among :data:`NEAREST_POOL` pairs of ``D``. It looks at the truth, so it is a
check of the data's coverage, not a baseline: where it is not far below the marginal's, ``D`` holds few pairs
near the policy's futures, and neither G (trained on ``D``) nor a resampling of ``D`` can be expected to reach them.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import multiprocessing
import signal
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

from baselines.idle import IdleConfig, check_state_dims, learned_discount, make_idle
from baselines.mujoco_state import set_state_from_obs
from baselines.termination import termination_fn
from offirl_bench.config import check_config, parse_overrides
from offirl_bench.data import Transitions, load_offline_data
from offirl_bench.dataset_builder import suite_datasets_dir
from offirl_bench.envs import make_env
from offirl_bench.errors import UserError
from offirl_bench.nn import load_actor
from offirl_bench.options import add_overrides_option, add_threads_option, folder, set_threads
from offirl_bench.results import POLICY_WORKDIR, save_figure_atomically, write_file_atomically
from offirl_bench.tasks import dataset_env, get_task
from offirl_bench.threads import ProgressBar, parse_threads, use_threads

CSV_FIELDS = [
    "policy",
    "policy_return",
    "discount",
    "generator_loss",
    "sample_by",
    "updates",
    "mmd",
    "reference_mmd",
    "resampled_mmd",
    "marginal_mmd",
    "successor_mmd",
    "nearest_data_mmd",
]
MARGINAL_DRAWS = 10
"""Independent draws of the data-marginal baseline whose MMD^2 is averaged: five draws of 200 pairs gave 0.026 to
0.034 (hopper-mixed, policy step-0120000, g 0.9), a spread as wide as the gaps the targets judge."""
NEAREST_POOL = 100_000
"""Pairs of ``D`` searched for each real future pair's nearest one (``nearest_data_mmd``)."""
RESAMPLING_POOL = 4096
"""Pairs drawn from ``D`` for the E-resampling baseline, shared by all start states of one measurement."""


def mmd_squared(x: np.ndarray, y: np.ndarray) -> float:
    """Unbiased MMD^2 with the RBF kernel ``exp(-||a - b||^2 / d)``, ``d`` the feature dimension."""
    d = x.shape[1]

    def kernel(a, b):
        sq = (a**2).sum(1)[:, None] + (b**2).sum(1)[None, :] - 2 * a @ b.T
        return np.exp(-np.maximum(sq, 0) / d)

    kxx, kyy, kxy = kernel(x, x), kernel(y, y), kernel(x, y)
    n, m = len(x), len(y)
    return float(
        (kxx.sum() - np.trace(kxx)) / (n * (n - 1)) + (kyy.sum() - np.trace(kyy)) / (m * (m - 1)) - 2 * kxy.mean()
    )


def real_future_pairs(env_id: str, actor, starts: np.ndarray, discount: float, seed: int) -> np.ndarray:
    """One on-policy future pair ``concat(s_t, a_t)`` per start state, ``t ~ Geometric(1 - g)``."""
    return real_futures(env_id, actor, starts, discount, seed)[0]


def real_futures(env_id: str, actor, starts: np.ndarray, discount: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`real_future_pairs`, and for each pair whether its episode ended there by termination: a pair at a
    terminal state (the episode stays at it, as the environment's termination rule ends it)."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    env = make_env(env_id)
    pairs, ended = [], []
    for i, start in enumerate(starts):
        env.reset(seed=seed * 100_003 + i)
        set_state_from_obs(env, start)
        horizon = rng.geometric(1 - discount)
        obs, pair, terminated = start, None, False
        for _ in range(horizon):
            obs, _, terminated, truncated, _ = env.step(sample_action(actor, obs))
            pair = (obs, sample_action(actor, obs))
            if terminated or truncated:
                break
        pairs.append(np.concatenate(pair))
        ended.append(terminated)
    env.close()
    return np.asarray(pairs), np.asarray(ended, dtype=bool)


def sample_action(actor, obs: np.ndarray) -> np.ndarray:
    """One action of ``actor`` at a raw state, drawn from torch's global generator."""
    with torch.no_grad():
        return actor.sample(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0][0].numpy()


def data_marginal_pairs(data, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` pairs ``concat(s, a)`` drawn uniformly from ``D``: the baseline of no learning at all."""
    index = rng.integers(len(data.obs), size=n)
    return np.concatenate([data.obs[index], data.action[index]], 1)


def successor_pairs(data, start_index: np.ndarray, actor) -> np.ndarray:
    """The data's next state after each start state with the policy's action there: the occupancy of ``g = 0``."""
    next_obs = data.next_obs[start_index]
    return np.asarray([np.concatenate([s, sample_action(actor, s)]) for s in next_obs])


def nearest_pairs(candidates: np.ndarray, targets: np.ndarray, chunk: int = 20_000) -> np.ndarray:
    """For each target row, the candidate row nearest to it in Euclidean distance."""
    best_distance, best = np.full(len(targets), np.inf), np.zeros(len(targets), dtype=np.int64)
    target_norms = (targets**2).sum(1)[:, None]
    for start in range(0, len(candidates), chunk):
        block = candidates[start : start + chunk]
        distance = target_norms + (block**2).sum(1)[None, :] - 2 * targets @ block.T
        closest = distance.argmin(1)
        closest_distance = distance[np.arange(len(targets)), closest]
        closer = closest_distance < best_distance
        best_distance[closer], best[closer] = closest_distance[closer], start + closest[closer]
    return candidates[best]


@dataclass
class Truth:
    """The real on-policy future pairs of one (policy, discount) and the baselines that need no Idle."""

    pairs: np.ndarray
    reference_mmd: float
    marginal_mmd: float
    successor_mmd: float
    nearest_data_mmd: float
    terminal_share: float
    """The share of :attr:`pairs` at terminal states (not a CSV column)."""


def measure_truth(task, data, actor, start_index: np.ndarray, discount: float, scale: np.ndarray, seed: int) -> Truth:
    """Real future pairs from the start states (two independent sets) and the learning-free baselines."""
    starts = data.obs[start_index]
    truth, ended = real_futures(task.env_id, actor, starts, discount, seed)
    truth = in_kernel_units(truth, scale)
    second = in_kernel_units(real_future_pairs(task.env_id, actor, starts, discount, seed + 1), scale)
    marginal_rng = np.random.default_rng(seed + 2)
    marginal = [
        in_kernel_units(data_marginal_pairs(data, len(starts), marginal_rng), scale) for _ in range(MARGINAL_DRAWS)
    ]
    marginal_mmd = float(np.mean([mmd_squared(pairs, truth) for pairs in marginal]))
    successor = in_kernel_units(successor_pairs(data, start_index, actor), scale)
    nearest = nearest_pairs(nearest_candidates(data, scale, seed), truth)
    mmds = mmd_squared(truth, second), marginal_mmd, mmd_squared(successor, truth), mmd_squared(nearest, truth)
    return Truth(truth, *mmds, terminal_share=float(ended.mean()))


def nearest_candidates(data, scale: np.ndarray, seed: int) -> np.ndarray:
    """The :data:`NEAREST_POOL` pairs of ``D``, in the kernel's units, that ``nearest_data_mmd`` searches."""
    return in_kernel_units(data_marginal_pairs(data, NEAREST_POOL, np.random.default_rng(seed + 3)), scale)


def kernel_scale(data, state_dims: int = 0) -> np.ndarray:
    """The kernel's feature scale over ``concat(s, a)``: the data's standard deviations, and infinite for the state
    dimensions past the first ``state_dims`` (0: none), which :func:`in_kernel_units` then leaves out, so the MMD
    is measured on what an Idle of :attr:`~baselines.idle.IdleConfig.state_dims` reads."""
    check_state_dims(state_dims, data.obs.shape[1])
    scale = np.concatenate([data.obs.std(0), data.action.std(0)]) + 1e-6
    if state_dims > 0:
        scale[state_dims : data.obs.shape[1]] = np.inf
    return scale


def in_kernel_units(pairs: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Raw ``concat(s, a)`` rows as the MMD's kernel features: divided by ``scale``, its infinite columns left out."""
    return (pairs / scale)[:, np.isfinite(scale)]


def shared_inputs(
    data, starts: int, seed: int, state_dims: int = 0
) -> tuple[dict, np.ndarray, np.ndarray, torch.Tensor]:
    """What every learner of one experiment shares: ``D`` as Idle's tensors, the kernel's feature scale
    (:func:`kernel_scale`), the indices of the start states and the resampling pool."""
    real = {
        "obs": torch.as_tensor(data.obs),
        "action": torch.as_tensor(data.action),
        "next_obs": torch.as_tensor(data.next_obs),
        "done": torch.as_tensor(data.terminated, dtype=torch.float32),
    }
    scale = kernel_scale(data, state_dims)
    rng = np.random.default_rng(seed)
    start_index = rng.choice(len(data.obs), starts, replace=False)
    pool = torch.as_tensor(data_marginal_pairs(data, RESAMPLING_POOL, rng), dtype=torch.float32)
    return real, scale, start_index, pool


def run_experiment(
    task_id: str,
    policies: list[dict],
    discounts: list[float],
    generator_losses: list[str],
    updates: int,
    eval_every: int,
    starts: int,
    seed: int,
    out_dir: Path,
    idle_overrides: dict | None = None,
    workers: int = 1,
    threads: int | None = 1,
) -> Path:
    """Train Idle for every (policy, discount, generator loss), writing ``<task>.csv`` and ``<task>.png``; with
    ``workers > 1`` the policies run in that many processes at once, each with ``threads`` torch threads (``None``:
    ``auto``), and give the same rows as one process with as many threads."""
    plan = ExperimentPlan(task_id, discounts, generator_losses, updates, eval_every, starts, seed, idle_overrides or {})
    if workers == 1:
        inputs = plan.inputs()
        per_policy = [plan.policy_rows(policy, inputs) for policy in policies]
    else:
        per_policy = _rows_in_workers(plan, policies, workers, threads)
    order = {p["name"]: i for i, p in enumerate(policies)}
    rows = sorted(
        itertools.chain.from_iterable(per_policy),
        key=lambda r: (order[r["policy"]], r["discount"], r["generator_loss"], r["updates"]),
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / f"{task_id}.csv"
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=CSV_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    write_file_atomically(csv_path, text.getvalue())
    plot(rows, out_dir / f"{task_id}.png", task_id)
    return csv_path


@dataclass(frozen=True)
class ExperimentPlan:
    """What one idle-mmd experiment measures, the same for every policy (so a worker process can take one)."""

    task_id: str
    discounts: list[float]
    generator_losses: list[str]
    updates: int
    eval_every: int
    starts: int
    seed: int
    idle_overrides: dict

    def inputs(self) -> ExperimentInputs:
        """``D`` of the task and what every learner shares (:func:`shared_inputs`)."""
        offline = load_offline_data(get_task(self.task_id))
        data = offline.all()
        shared = shared_inputs(data, self.starts, self.seed, self.idle_overrides.get("state_dims", 0))
        return ExperimentInputs(data, len(offline.expert), *shared)

    def policy_rows(self, policy: dict, inputs: ExperimentInputs) -> list[dict]:
        """The CSV rows of one policy: its truths, then one Idle learner per generator loss and learnt discount."""
        task, data = get_task(self.task_id), inputs.data
        actor, _ = load_actor(policy["path"])
        truths = {
            d: measure_truth(task, data, actor, inputs.start_index, d, inputs.scale, self.seed) for d in self.discounts
        }
        starts = torch.as_tensor(data.obs[inputs.start_index])
        rows = []
        for loss in self.generator_losses:
            config = IdleConfig(generator_loss=loss, **self.idle_overrides)
            for served in discounts_by_learner(config, self.discounts):
                terminated = termination_fn(task.env_id)
                run = IdleRun(
                    inputs.real,
                    actor,
                    max(served),
                    config,
                    starts,
                    inputs.pool,
                    inputs.scale,
                    self.seed,
                    terminated,
                    inputs.expert_rows,
                )
                desc = f"Idle {policy['name']} g={'/'.join(map(str, served))} {loss}"
                for point in run.train({d: truths[d].pairs for d in served}, self.updates, self.eval_every, desc):
                    discount = point.pop("discount")
                    setting = {"policy": policy["name"], "policy_return": policy["return"], "discount": discount}
                    learner = {"generator_loss": loss, "sample_by": config.sample_by}
                    rows.append({**setting, **learner, **point, **truth_columns(truths[discount])})
        return rows


@dataclass
class ExperimentInputs:
    """What every learner of one experiment shares: ``D`` itself, its expert rows' count, and
    :func:`shared_inputs`."""

    data: Transitions
    expert_rows: int
    real: dict
    scale: np.ndarray
    start_index: np.ndarray
    pool: torch.Tensor


def _rows_in_workers(plan: ExperimentPlan, policies: list[dict], workers: int, threads: int | None) -> list[list]:
    """Each policy's rows from a pool of ``workers`` processes; an interrupt stops them at once."""
    spawn = multiprocessing.get_context("spawn")  # a forked torch can hang on its thread pool
    pool = ProcessPoolExecutor(workers, mp_context=spawn, initializer=_start_worker, initargs=(plan, threads))
    try:
        return list(pool.map(_worker_policy_rows, itertools.repeat(plan), policies))
    except BrokenProcessPool as exc:
        raise UserError(f"an idle-mmd worker process died ({exc}); nothing was written, try fewer --workers") from exc
    except KeyboardInterrupt:
        pool.shutdown(wait=False, cancel_futures=True)
        for worker in multiprocessing.active_children():
            worker.terminate()
            worker.join()
        raise
    finally:
        pool.shutdown(cancel_futures=True)


_worker_inputs: ExperimentInputs | None = None
"""A worker process's inputs, loaded once when it starts."""


def _start_worker(plan: ExperimentPlan, threads: int | None) -> None:
    global _worker_inputs
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the workers, without a traceback from each
    use_threads(threads)
    _worker_inputs = plan.inputs()


def _worker_policy_rows(plan: ExperimentPlan, policy: dict) -> list[dict]:
    return plan.policy_rows(policy, _worker_inputs)


def discounts_by_learner(config: IdleConfig, discounts: list[float]) -> list[list[float]]:
    """The discounts grouped by the one Idle learner that samples them: those whose learnt discount
    (:func:`baselines.idle.learned_discount`) is the same share a learner, composed to each."""
    groups: dict[float, list[float]] = {}
    for discount in discounts:
        groups.setdefault(learned_discount(config, discount), []).append(discount)
    return list(groups.values())


def truth_columns(truth: Truth) -> dict:
    """The CSV columns that depend on the truth alone."""
    return {
        "reference_mmd": truth.reference_mmd,
        "marginal_mmd": truth.marginal_mmd,
        "successor_mmd": truth.successor_mmd,
        "nearest_data_mmd": truth.nearest_data_mmd,
    }


class IdleRun:
    """One Idle learner trained on ``D`` for one policy, measured against the truth of each discount it samples
    every ``eval_every`` updates."""

    def __init__(
        self,
        real,
        actor,
        discount: float,
        config: IdleConfig,
        starts,
        pool,
        scale: np.ndarray,
        seed: int,
        terminated,
        expert_rows: int = 0,
    ):
        """``pool`` (uniform over ``D``) is the resampled baseline's, unless Idle's pools are not uniform
        (:attr:`~Idle.pools_are_uniform`: a share of ``D_E``, whose rows are ``D``'s first ``expert_rows``, or
        ``D``'s terminal states among the pairs): then the run draws a pool of its own from Idle's pairs, the
        marginal that E's odds are relative to."""
        self.generator = torch.Generator().manual_seed(seed)  # training's draws
        self.measuring = torch.Generator().manual_seed(seed + 1)  # the measurements', so they leave training alone
        self.idle = make_idle(real, discount, config, self.generator, terminated, expert_rows)
        if not self.idle.pools_are_uniform:
            pool = self.idle.data_pool(len(pool), torch.Generator().manual_seed(seed + 2))
        self.real, self.actor, self.config = real, actor, config
        self.starts, self.pool, self.scale = starts, pool, scale

    def policy_sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions of the measured policy (drawn from ``generator``, by default training's), for Idle's targets."""
        with torch.no_grad():
            return self.actor.sample(states, generator or self.generator)[0]

    def measure(self, truth: np.ndarray, discount: float) -> dict:
        """The generated and the E-resampled pairs' MMD to the truth of ``discount``."""
        policy = partial(self.policy_sample, generator=self.measuring)
        generated = self.idle.generate(self.starts, self.measuring, discount, policy)
        resampled = self.idle.resampled(self.starts, self.pool, policy, self.measuring, discount)
        return {
            "mmd": mmd_squared(self.features(generated), truth),
            "resampled_mmd": mmd_squared(self.features(resampled), truth),
        }

    def features(self, pairs: tuple[torch.Tensor, torch.Tensor]) -> np.ndarray:
        """``concat(s+, a+)`` in the units of the MMD's kernel."""
        return in_kernel_units(torch.cat(pairs, -1).numpy(), self.scale)

    def update(self) -> dict[str, torch.Tensor]:
        """One Idle update on a batch of ``D``, from training's draws."""
        return self.idle.update(self.idle.batch(self.real, self.generator), self.policy_sample, self.generator)

    def train(self, truths: dict[float, np.ndarray], updates: int, eval_every: int, desc: str) -> list[dict]:
        """``updates`` Idle updates, with a measurement per discount at 0 and every ``eval_every``."""
        points = []
        bar = ProgressBar(total=updates, desc=desc, mininterval=5)
        for step in range(updates + 1):
            if step % eval_every == 0:
                points += [{"discount": d, "updates": step, **self.measure(truth, d)} for d, truth in truths.items()]
            if step < updates:
                self.update()
                bar.update(1)
        bar.close()
        return points


def plot(rows: list[dict], path: Path, task_id: str) -> None:
    """MMD against Idle updates: one panel per (discount, policy), the baselines as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    discounts = sorted({r["discount"] for r in rows})
    policies = sorted({r["policy"] for r in rows})
    losses = sorted({r["generator_loss"] for r in rows})
    fig, axes = plt.subplots(
        len(discounts), len(policies), figsize=(4.2 * len(policies), 3.3 * len(discounts)), squeeze=False
    )
    for (i, discount), (j, name) in itertools.product(enumerate(discounts), enumerate(policies)):
        ax, first = axes[i][j], None
        for k, loss in enumerate(losses):
            series = [r for r in rows if (r["discount"], r["policy"], r["generator_loss"]) == (discount, name, loss)]
            steps, first_row = [r["updates"] for r in series], series[0]
            ax.plot(steps, [r["mmd"] for r in series], color=f"C{k}", label=f"{samples_label(first_row)} ({loss})")
            ax.plot(steps, [r["resampled_mmd"] for r in series], color=f"C{k}", ls=":", label=f"E-resampled ({loss})")
            first = series[0]
        ax.axhline(first["marginal_mmd"], color="0.4", ls="-.", lw=1, label="data marginal")
        ax.axhline(first["successor_mmd"], color="0.6", ls=(0, (1, 3)), lw=1.2, label="one-step successor")
        if "nearest_data_mmd" in first:  # CSVs written before the column have no coverage line
            ax.axhline(first["nearest_data_mmd"], color="C3", ls=(0, (3, 1, 1, 1)), lw=0.8, label="nearest pairs of D")
        ax.axhline(first["reference_mmd"], color="k", ls="--", lw=0.8, label="real vs real")
        ax.set(title=f"{name} (return {first['policy_return']:.0f}), g = {discount}", xlabel="Idle updates")
        ax.set_ylabel("MMD² to real future pairs")
        ax.set_ylim(bottom=min(0.0, first["reference_mmd"]) - 0.005)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"Idle on {task_id}: Idle's samples (solid) and E-resampled (dotted) pairs against the baselines")
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)


def samples_label(row: dict) -> str:
    """What drew a row's ``mmd`` pairs (``Idle.generate``): G, or E's resampling under ``sample_by=resampling``;
    a CSV written before the ``sample_by`` column does not say."""
    return {"generator": "G", "resampling": "Idle by E-resampling"}.get(row.get("sample_by"), "Idle's samples")


def read_rows(path: Path) -> list[dict]:
    """The rows of a CSV that :func:`run_experiment` wrote, numbers as numbers (to draw its figure again)."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    text = {"policy", "generator_loss", "sample_by"}
    return [{k: (v if k in text else float(v)) for k, v in row.items()} for row in rows]


IDLE_POLICY_FRACTIONS = (0.2, 0.5, 1.0)
"""The experiment's policies: the snapshots of a SAC run whose returns are closest to these shares of its last."""


def pick_idle_policies(env: str, workdir: Path, datasets_dir: Path | None = None) -> list[dict]:
    """Copy the snapshots of a ``datasets train-policy`` run (see :data:`IDLE_POLICY_FRACTIONS`) to
    ``datasets/policies/<env>/idle/`` and list them in its ``policies.json``."""
    import shutil

    from offirl_bench.behaviour import run_curve

    rows = run_curve(workdir)
    target = (datasets_dir or suite_datasets_dir()) / "policies" / env / "idle"
    target.mkdir(parents=True, exist_ok=True)
    listed = []
    for fraction in IDLE_POLICY_FRACTIONS:
        row = min(rows, key=lambda r: abs(r["eval_return"] - fraction * rows[-1]["eval_return"]))
        name = f"step-{row['step']:07d}"
        shutil.copyfile(workdir / "actors" / row["actor"], target / f"{name}.pt")
        listed.append({"name": name, "file": f"{name}.pt", "return": row["eval_return"]})
    write_file_atomically(target / "policies.json", json.dumps(listed, indent=2) + "\n")
    return listed


def idle_policies(env: str) -> list[dict]:
    """The behaviour policies of the experiment: ``datasets/policies/<env>/idle/policies.json``."""
    index = suite_datasets_dir() / "policies" / env / "idle" / "policies.json"
    if not index.exists():
        raise UserError(f"{index} is missing: it lists the policy checkpoints of the Idle experiment")
    listed = json.loads(index.read_text())
    return [{**p, "path": index.parent / p["file"]} for p in listed]


def register(commands) -> None:
    """Add ``idle-mmd`` to the command line."""
    p = commands.add_parser("idle-mmd", help="the paper's Idle experiment: MMD of generated vs real future pairs")
    p.add_argument("--task", default="hopper-mixed")
    p.add_argument("--discount", type=float, nargs="+", default=[0.9, 0.99])
    p.add_argument(
        "--generator-loss", nargs="+", default=["adversarial", "weighted_mle"], choices=["adversarial", "weighted_mle"]
    )
    p.add_argument("--updates", type=int, default=10_000)
    p.add_argument("--eval-every", type=int, default=1_000)
    p.add_argument("--starts", type=int, default=300, help="start states (and real samples) per MMD estimate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=folder, default=Path("leaderboard") / "idle-mmd")
    p.add_argument("--redraw", action="store_true", help="only draw the figure again from the CSV in --out")
    p.add_argument(
        "--pick-from",
        type=Path,
        metavar="WORKDIR",
        help="only pick the experiment's policies from a train-policy run (e.g. "
        f"{POLICY_WORKDIR}/<env>) into the suite's datasets/policies/<env>/idle/",
    )
    add_overrides_option(p, "IdleConfig fields for every learner, e.g. --set lr=3e-4 batch_size=512")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="policies trained at a time, each in its own process with --threads torch threads (default 1); "
        "the rows are those of one process with as many threads",
    )
    add_threads_option(p)
    p.set_defaults(func=_cmd)


def _cmd(args) -> None:
    env = dataset_env(get_task(args.task).expert_dataset)
    if args.redraw:
        return _redraw(args.out / f"{get_task(args.task).id}.csv", args.task)
    if args.pick_from is not None:
        picked = pick_idle_policies(env, args.pick_from)
        return print(f"{env}: " + ", ".join(f"{p['name']} (return {p['return']:.0f})" for p in picked))
    if args.updates < 1 or args.eval_every < 1 or args.starts < 2 or args.seed < 0 or args.workers < 1:
        raise UserError("idle-mmd needs --updates, --eval-every and --workers >= 1, --starts >= 2 and --seed >= 0")
    if any(not 0 <= d < 1 for d in args.discount):
        raise UserError(f"--discount takes values in [0, 1), got {' '.join(map(str, args.discount))}")
    overrides = parse_overrides(IdleConfig, args.overrides)
    if "generator_loss" in overrides:
        raise UserError("idle-mmd sets generator_loss with --generator-loss, not --set")
    check_config(IdleConfig(**overrides))
    set_threads(args)
    policies = idle_policies(env)
    started = time.perf_counter()
    path = run_experiment(
        args.task,
        policies,
        args.discount,
        args.generator_loss,
        args.updates,
        args.eval_every,
        args.starts,
        args.seed,
        args.out,
        overrides,
        workers=args.workers,
        threads=parse_threads(args.threads),
    )
    minutes = (time.perf_counter() - started) / 60
    print(f"wrote {path} and {path.with_suffix('.png')} ({minutes:.1f} min)")


def _redraw(csv_path: Path, task_id: str) -> None:
    if not csv_path.exists():
        raise UserError(f"{csv_path} is missing: run idle-mmd without --redraw first")
    try:
        rows = read_rows(csv_path)
        plot(rows, csv_path.with_suffix(".png"), task_id)
    except (KeyError, ValueError) as exc:
        raise UserError(f"{csv_path} is not a CSV that idle-mmd wrote ({type(exc).__name__}: {exc})") from exc
    print(f"wrote {csv_path.with_suffix('.png')}")
