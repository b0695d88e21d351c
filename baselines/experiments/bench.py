"""``offirl-bench bench``: update rates of the COMBO learner and of dynamics training, and the rate of Idle's
E-resampling, beside the limit that the machine's measured matrix-multiply throughput sets.

Registered through the ``offirl_bench.commands`` entry-point group, so the
suite's command line runs it without importing the baselines itself.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from baselines.combo import ComboLearner, LearnerConfig
from baselines.dynamics import DynamicsConfig, DynamicsEnsemble
from baselines.idle import HIDDEN_PASS_PAIRS, RESAMPLING_ROWS, IdleConfig, make_idle
from offirl_bench.data import Transitions
from offirl_bench.errors import UserError
from offirl_bench.nn import descend, fused_adam
from offirl_bench.options import add_threads_option, set_threads
from offirl_bench.results import machine_facts, write_file_atomically
from offirl_bench.threads import adapt_threads

OBS_DIM, ACT_DIM, ROWS = 11, 3, 20_000


def synthetic_hopper_data(rows: int = ROWS, seed: int = 0) -> Transitions:
    """Random transitions of Hopper's shapes (the speed of an update does not depend on the values)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(rows, OBS_DIM)).astype(np.float32)
    obs[:, 0] = 1.25
    return Transitions(
        obs=obs,
        action=rng.uniform(-1, 1, (rows, ACT_DIM)).astype(np.float32),
        next_obs=obs + 0.01,
        terminated=np.zeros(rows, bool),
        truncated=np.zeros(rows, bool),
        timestep=np.zeros(rows, np.int64),
        episode_id=np.zeros(rows, np.int64),
        episode_starts=obs[:1],
        reward=rng.normal(size=rows).astype(np.float32),
    )


def synthetic_learner(config, data: Transitions, model, expert_rows: int = 0, total_updates: int = 0) -> ComboLearner:
    """A COMBO learner on synthetic Hopper-shaped data (actions in [-1, 1], the CPU, generator seed 0)."""
    return ComboLearner(
        config,
        data,
        model,
        "Hopper-v5",
        -np.ones(ACT_DIM),
        np.ones(ACT_DIM),
        torch.Generator().manual_seed(0),
        torch.device("cpu"),
        expert_rows=expert_rows,
        total_updates=total_updates,
    )


def matmul_gflops(size: int = 1024, repeats: int = 20, dtype: torch.dtype = torch.float32) -> float:
    """Measured matrix-multiply throughput (GFLOP/s) in ``dtype``, median of ``repeats`` square products."""
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return 2 * size**3 / statistics.median(times) / 1e9


def interleaved_rates(steps: dict, repeats: int = 5, per_repeat: int = 30, warmup: int = 10) -> dict[str, float]:
    """Median calls per second of each step over ``repeats`` rounds, every round timing one block of
    ``per_repeat`` calls of each step in turn, so that a change of the machine's load between rounds falls on
    every case alike and their ratios stay comparable (``--threads auto`` follows the load between blocks)."""
    for step in steps.values():
        for _ in range(warmup):
            step()
    rates: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            adapt_threads()
            start = time.perf_counter()
            for _ in range(per_repeat):
                step()
            rates[name].append(per_repeat / (time.perf_counter() - start))
    return {name: statistics.median(values) for name, values in rates.items()}


def flops_of(step) -> int:
    """Floating-point operations of one call, counted by torch."""
    counter = FlopCounterMode(display=False)
    with counter:
        step()
    return counter.get_total_flops()


def combo_learner_step(hidden: int, layers: int, batch: int, samples: int = 10, precision: str = "float32"):
    """One COMBO learner update at the given sizes (model rollouts every 1000 updates, as in the paper)."""
    config = LearnerConfig(
        hidden=hidden,
        layers=layers,
        batch_size=batch,
        cql_samples=samples,
        rollout_every=1000,
        rollout_batch=5000,
        precision=precision,
    )
    return learner_step(config)


def standard_learner_step(precision: str = "float32", compiled: bool = True, samples: int = 10):
    """One update of the learner as the ``standard`` budget sets it (3x64, batch 512, layer-normalised critics, a
    quarter of the real rows from expert rows, critics compiled; the timed updates fall between two rounds of
    model rollouts). ``compiled=False``: the critics run eagerly; ``samples``: the conservative term's actions per
    model state (``cql_samples``)."""
    config = LearnerConfig(
        lr=3e-4,
        critic_layer_norm=True,
        expert_fraction=0.25,
        compile_critics=compiled,
        precision=precision,
        cql_samples=samples,
    )
    return learner_step(config, expert_rows=ROWS // 20)


def learner_step(config: LearnerConfig, expert_rows: int = 0):
    """One update of a learner with ``config`` on synthetic data, its model buffer filled first."""
    data = synthetic_hopper_data()
    model = DynamicsEnsemble(OBS_DIM, ACT_DIM, DynamicsConfig(), with_reward=True)
    learner = synthetic_learner(config, data, model, expert_rows=expert_rows)
    learner.rollout()
    learner.updates = 1
    return lambda: learner.update(lambda b: b["true_reward"])


def dynamics_step(hidden: int, members: int = 7, layers: int = 4, batch: int = 256, precision: str = "float32"):
    """One dynamics-ensemble update at the given sizes."""
    config = DynamicsConfig(members=members, hidden=hidden, layers=layers, batch_size=batch, precision=precision)
    model = DynamicsEnsemble(OBS_DIM, ACT_DIM, config, with_reward=True)
    optimiser = fused_adam(model.parameters(), config.lr)
    obs, action = torch.randn(members, batch, OBS_DIM), torch.randn(members, batch, ACT_DIM)
    target = torch.randn(members, batch, OBS_DIM + 1)

    def step():
        loss = model.loss(obs, action, target)
        descend(optimiser, loss)

    return step


def idle_resampling_step(pairs_per_pass: int, states: int = 200, pool_size: int = 4096):
    """One E-resampling of ``states`` Ant-shaped states (105 dimensions, 8 actions) over a pool of ``pool_size``
    pairs, by an untrained Idle set as issue 13's Ant runs set it (conditioned on the state and the action, reading
    27 state dimensions), at most ``pairs_per_pass`` (state, pair) rows meeting E's hidden layers at a time."""
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.normal(size=(ROWS, 105)), dtype=torch.float32)
    action = torch.as_tensor(rng.uniform(-1, 1, (ROWS, 8)), dtype=torch.float32)
    config = IdleConfig(condition="state_action", sample_by="resampling", state_dims=27)
    generator = torch.Generator().manual_seed(0)
    idle = make_idle({"obs": obs, "action": action}, 0.9, config, generator)
    idle.hidden_pass_pairs, pool = pairs_per_pass, idle.data_pool(pool_size, generator)
    return lambda: idle.resample(obs[:states], action[:states], pool, generator)


CASES = {  # name: (the step's maker, the precision of its matrix products)
    "combo learner, paper sizes (3x64, batch 512, 10 actions)": (lambda: combo_learner_step(64, 3, 512), "float32"),
    "combo learner, standard budget (layer norm, expert rows, compiled critics)": (standard_learner_step, "float32"),
    "combo learner, standard budget, eager critics": (lambda: standard_learner_step(compiled=False), "float32"),
    "combo learner, standard budget, 5 actions per model state": (lambda: standard_learner_step(samples=5), "float32"),
    "combo learner, standard budget, bfloat16, eager critics": (
        lambda: standard_learner_step("bfloat16", compiled=False),
        "bfloat16",
    ),
    "combo learner, 3x256, batch 256, 10 actions": (lambda: combo_learner_step(256, 3, 256), "float32"),
    "combo learner, paper sizes, bfloat16": (lambda: combo_learner_step(64, 3, 512, precision="bfloat16"), "bfloat16"),
    "combo learner, 3x256, bfloat16": (lambda: combo_learner_step(256, 3, 256, precision="bfloat16"), "bfloat16"),
    "dynamics, 7 x 4x200, batch 256 per member": (lambda: dynamics_step(200), "float32"),
    "dynamics, 7 x 4x256, batch 256 per member": (lambda: dynamics_step(256), "float32"),
    "dynamics, 7 x 4x200, bfloat16 hidden layers": (lambda: dynamics_step(200, precision="bfloat16"), "bfloat16"),
    "dynamics, 7 x 4x256, bfloat16 hidden layers": (lambda: dynamics_step(256, precision="bfloat16"), "bfloat16"),
    "idle resampling, 200 states, pool 4096, one state per pass": (
        lambda: idle_resampling_step(HIDDEN_PASS_PAIRS),
        "float32",
    ),
    "idle resampling, 200 states, pool 4096, 256 states per pass": (
        lambda: idle_resampling_step(RESAMPLING_ROWS),
        "float32",
    ),
}


def run_benchmarks(repeats: int = 5, only: list[str] | None = None) -> list[dict]:
    """Measure every case (interleaved, :func:`interleaved_rates`); returns one row each with the median rate and
    the matmul-bound rate.

    A bfloat16 case's limit takes all its products at the bfloat16 rate (its
    input layer and head are float32), so it bounds the rate from above.
    """
    peaks = {name: matmul_gflops(dtype=getattr(torch, name)) for name in ("float32", "bfloat16")}
    chosen = {name: case for name, case in CASES.items() if not only or any(text in name for text in only)}
    steps, flops = {}, {}
    for name, (make, _) in chosen.items():
        steps[name] = make()
        steps[name]()  # a compiled module's first call compiles it; made under the flop counter's mode, it stays eager
        flops[name] = flops_of(steps[name])
    rates = interleaved_rates(steps, repeats=repeats)
    return [
        {
            "case": name,
            "updates_per_s": rates[name],
            "gflop_per_update": flops[name] / 1e9,
            "matmul_limit_per_s": peaks[precision] * 1e9 / flops[name],
            "matmul_gflops": peaks[precision],
            "precision": precision,
        }
        for name, (_, precision) in chosen.items()
    ]


def register(commands) -> None:
    """Add ``bench`` to the command line."""
    p = commands.add_parser("bench", help="measure update rates beside the matrix-multiply limit")
    p.add_argument("--repeats", type=int, default=5, help="timed blocks per case (the median is reported)")
    p.add_argument("--out", type=Path, help="also write the rows as JSON")
    p.add_argument("--only", metavar="TEXT", nargs="+", help="only the cases whose name contains one of these texts")
    add_threads_option(p)
    p.set_defaults(func=_cmd)


def _cmd(args) -> None:
    if args.repeats < 1:
        raise UserError(f"--repeats must be at least 1, got {args.repeats}")
    set_threads(args)
    machine = machine_facts()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads (--threads {args.threads}), {machine['cpu']}")
    rows = []
    for row in run_benchmarks(repeats=args.repeats, only=args.only):
        row["threads"] = torch.get_num_threads()
        row["machine"] = machine
        rows.append(row)
        print(
            f"{row['case']:<58} {row['updates_per_s']:8.1f} updates/s   matmul limit "
            f"{row['matmul_limit_per_s']:8.1f}/s ({row['gflop_per_update']:.2f} GFLOP/update, "
            f"{row['matmul_gflops']:.0f} GFLOP/s)"
        )
    if args.out:
        write_file_atomically(args.out, json.dumps(rows, indent=2) + "\n")
