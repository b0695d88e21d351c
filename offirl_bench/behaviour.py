"""Online SAC that trains the behaviour policies the datasets are collected with.

Resumable: the whole training state (networks, optimisers, replay buffer,
random-number generators) is checkpointed at every evaluation, and
``train_policy(..., resume=True)`` continues where the last checkpoint left off.
Every evaluation also saves the actor on its own, so the ``medium`` policy can
be picked afterwards from the training curve.
"""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from offirl_bench.buffer import RingBuffer
from offirl_bench.envs import make_env
from offirl_bench.errors import UserError
from offirl_bench.evaluate import EvalProtocol, evaluate
from offirl_bench.nn import save_actor
from offirl_bench.results import save_figure_atomically, save_torch_atomically, write_file_atomically
from offirl_bench.sac import SAC, SACConfig
from offirl_bench.threads import ProgressBar

CURVE_FIELDS = ["step", "episodes", "eval_return", "eval_std", "wall_s", "steps_per_s", "actor"]


@dataclass
class PolicyTrainingConfig:
    """Budget and hyper-parameters of one online SAC run."""

    total_steps: int = 1_000_000
    """Environment steps in all (one update per step after ``start_steps``)."""
    start_steps: int = 10_000
    """Uniform-random steps that seed the replay buffer before learning starts."""
    batch_size: int = 256
    """Transitions per update."""
    eval_every: int = 10_000
    """Steps between evaluations, actor snapshots and resumable checkpoints."""
    eval_episodes: int = 10
    """Deterministic episodes per evaluation."""
    seed: int = 0
    """Seed of the environment, the networks and the replay sampling."""
    stop_at_return: float | None = None
    """Stop at the first evaluation whose mean return reaches this (``None``: train for ``total_steps``)."""
    sac: SACConfig = field(default_factory=SACConfig)
    """The SAC learner's hyper-parameters."""


def train_policy(
    env_id: str,
    workdir: Path,
    config: PolicyTrainingConfig,
    resume: bool = False,
    device: torch.device | None = None,
) -> Path:
    """Train SAC on ``env_id``, writing ``curve.csv``, ``actors/`` and ``state.pt`` under ``workdir``."""
    device = device or torch.device("cpu")
    workdir.mkdir(parents=True, exist_ok=True)
    state_path = workdir / "state.pt"
    if not resume and state_path.exists():
        raise UserError(f"{workdir} already holds a training run; pass --resume to continue it")
    env = make_env(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    torch.manual_seed(config.seed)
    sac = SAC(
        obs_dim, act_dim, config.sac, torch.as_tensor(env.action_space.low), torch.as_tensor(env.action_space.high)
    ).to(device)
    shapes = {"obs": (obs_dim,), "action": (act_dim,), "reward": (), "next_obs": (obs_dim,), "done": ()}
    buffer = RingBuffer(config.total_steps, shapes, device)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    progress = {"step": 0, "episodes": 0}
    if resume and state_path.exists():
        progress = _load_state(state_path, sac, buffer, generator)
        rng = np.random.default_rng([config.seed, progress["step"]])
    _train_loop(env, env_id, sac, buffer, generator, rng, progress, config, workdir)
    return workdir


def _train_loop(env, env_id, sac, buffer, generator, rng, progress, config, workdir) -> None:
    obs, _ = env.reset(seed=config.seed + progress["episodes"])
    bar = ProgressBar(
        total=config.total_steps,
        initial=progress["step"],
        desc=f"SAC {env_id}",
        unit="step",
        mininterval=1.0 if sys.stderr.isatty() else 60.0,
        dynamic_ncols=True,
    )
    start, start_step = time.perf_counter(), progress["step"]
    while progress["step"] < config.total_steps:
        action = _behaviour_action(env, sac, obs, progress["step"] < config.start_steps, rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        row = {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs, "done": float(terminated)}
        buffer.add({k: np.asarray(v, dtype=np.float32)[None] for k, v in row.items()})
        obs = next_obs
        if terminated or truncated:
            progress["episodes"] += 1
            obs, _ = env.reset(seed=config.seed + progress["episodes"])
        progress["step"] += 1
        if progress["step"] >= config.start_steps:
            sac.update(buffer.sample(config.batch_size, generator))
        if progress["step"] % config.eval_every == 0 or progress["step"] == config.total_steps:
            rate = (progress["step"] - start_step) / (time.perf_counter() - start)
            row = _evaluate_and_checkpoint(env_id, sac, buffer, generator, progress, config, workdir, rate)
            bar.set_postfix(eval_return=f"{row['eval_return']:.0f}", steps_per_s=f"{rate:.0f}")
            if config.stop_at_return is not None and row["eval_return"] >= config.stop_at_return:
                break
        bar.update(1)
    bar.close()


def _behaviour_action(env, sac: SAC, obs: np.ndarray, explore_uniformly: bool, rng) -> np.ndarray:
    if explore_uniformly:
        return rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
    with torch.no_grad():
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=sac.log_alpha.device).unsqueeze(0)
        return sac.actor.sample(obs_t)[0][0].cpu().numpy()


def _evaluate_and_checkpoint(env_id, sac, buffer, generator, progress, config, workdir, rate) -> dict:
    actor = sac.actor
    device = sac.log_alpha.device

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return actor.deterministic(torch.as_tensor(obs, device=device)).cpu().numpy()

    result = evaluate(
        act, env_id, {}, EvalProtocol(episodes=config.eval_episodes, first_seed=10_000 + progress["step"])
    )
    (workdir / "actors").mkdir(exist_ok=True)
    actor_path = workdir / "actors" / f"actor-{progress['step']:07d}.pt"
    save_actor(actor, actor_path, step=progress["step"], eval_return=result["mean_return"])
    row = {
        "step": progress["step"],
        "episodes": progress["episodes"],
        "eval_return": result["mean_return"],
        "eval_std": result["std_return"],
        "wall_s": time.time(),
        "steps_per_s": rate,
        "actor": actor_path.name,
    }
    _append_curve(workdir / "curve.csv", row)
    _save_state(workdir / "state.pt", sac, buffer, generator, progress, config)
    return row


def _append_curve(path: Path, row: dict) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=CURVE_FIELDS, lineterminator="\n")
    if not path.exists():
        writer.writeheader()
    writer.writerow(row)
    write_file_atomically(path, (path.read_text() if path.exists() else "") + text.getvalue())


def _save_state(path: Path, sac, buffer, generator, progress, config) -> None:
    state = {
        "sac": sac.state_dict(),
        "buffer": buffer.state_dict(),
        "generator": generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "progress": dict(progress),
        "config": asdict(config),
    }
    save_torch_atomically(state, path)


def _load_state(path: Path, sac, buffer, generator) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UserError(f"cannot read training checkpoint {path}: {exc}") from exc
    try:
        sac.load_state_dict(state["sac"])
        buffer.load_state_dict(state["buffer"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        return dict(state["progress"])
    except (KeyError, RuntimeError) as exc:
        raise UserError(f"training checkpoint {path} is not one this version can resume: {exc}") from exc


def run_curve(workdir: Path) -> list[dict]:
    """The curve of the ``datasets train-policy`` run in ``workdir``; a folder without one is a one-line error."""
    if not (workdir / "curve.csv").exists():
        raise UserError(f"{workdir} holds no training run (no curve.csv); run datasets train-policy first")
    return read_curve(workdir / "curve.csv")


def read_curve(path: Path) -> list[dict]:
    """The rows of a training curve, numbers parsed (a step logged twice, by a resumed run, counts once)."""
    with path.open() as f:
        rows = list({int(r["step"]): r for r in csv.DictReader(f)}.values())
    for row in rows:
        row["step"], row["episodes"] = int(row["step"]), int(row["episodes"])
        for key in ("eval_return", "eval_std", "wall_s", "steps_per_s"):
            row[key] = float(row[key])
    return rows


def pick_policies(env: str, env_id: str, workdir: Path, datasets_dir: Path, seeds: dict | None = None) -> dict:
    """Pick ``expert`` (the final actor) and ``medium`` (the snapshot closest to a third of the expert's
    return) from a training run, copy them, the curve and its plot into ``datasets/policies/<env>/``,
    and write the recipe ``datasets/recipes/<env>.json`` (its policies in portable arithmetic, as the shipped
    recipes are, so that the build is the same bytes on every CPU)."""
    import shutil

    rows = run_curve(workdir)
    if len(rows) < 2:
        raise UserError(f"{workdir / 'curve.csv'} has fewer than two evaluations; train longer first")
    expert = rows[-1]
    medium = min(rows[:-1], key=lambda r: abs(r["eval_return"] - expert["eval_return"] / 3))
    target = datasets_dir / "policies" / env
    target.mkdir(parents=True, exist_ok=True)
    for kind, row in (("expert", expert), ("medium", medium)):
        shutil.copyfile(workdir / "actors" / row["actor"], target / f"{kind}.pt")
    shutil.copyfile(workdir / "curve.csv", target / "curve.csv")
    plot_curve(rows, expert, medium, env_id, target / "curve.png")
    recipe = {
        "env": env,
        "env_id": env_id,
        "datasets": {
            "expert": {
                "policy": f"policies/{env}/expert.pt",
                "episodes": 200,
                "seed": 100_000,
                "arithmetic": "portable",
            },
            "medium": {
                "policy": f"policies/{env}/medium.pt",
                "steps": 1_000_000,
                "seed": 200_000,
                "arithmetic": "portable",
            },
            "random": {"policy": "random", "steps": 1_000_000, "seed": 300_000},
        },
    }
    (datasets_dir / "recipes").mkdir(exist_ok=True)
    write_file_atomically(datasets_dir / "recipes" / f"{env}.json", json.dumps(recipe, indent=2) + "\n")
    return {"expert": expert, "medium": medium}


def plot_curve(rows: list[dict], expert: dict, medium: dict, env_id: str, path: Path) -> None:
    """The training curve with the expert and medium picks marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([r["step"] for r in rows], [r["eval_return"] for r in rows], color="0.3", lw=1.2)
    for row, name, colour in ((expert, "expert", "tab:green"), (medium, "medium", "tab:orange")):
        ax.scatter(
            [row["step"]],
            [row["eval_return"]],
            color=colour,
            zorder=3,
            label=f"{name}: step {row['step']:,}, return {row['eval_return']:.0f}",
        )
    ax.set(xlabel="environment steps", ylabel="evaluation return (10 episodes)", title=f"SAC on {env_id}")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)
