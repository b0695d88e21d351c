"""``offirl-bench idle-mmd``: the paper's Idle experiment (Section 6.1).

For several behaviour policies and discounts, Idle is trained on a task's data
and the maximum mean discrepancy between its generated future pairs
``(s+, a+) ~ G(s)`` and real on-policy ones is tracked over updates. Ground
truth: the MuJoCo state is set from ``s``, the policy runs in the real
environment, and the pair at a time drawn from a geometric distribution of
parameter ``1 - g`` (``t >= 1``) is kept; an episode that ends before that time
gives its last pair. The reference level is the MMD between two independent
real sample sets from the same start states. Features are standardised by the
data's standard deviations before the RBF kernel ``exp(-||x - y||^2 / d)``.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from baselines.idle import IdleConfig, idle_batch, make_idle
from offirl_bench.cli import add_threads_option, folder, set_threads
from offirl_bench.data import load_offline_data
from offirl_bench.dataset_builder import suite_datasets_dir
from offirl_bench.errors import UserError
from offirl_bench.mujoco_state import set_state_from_obs
from offirl_bench.nn import load_actor
from offirl_bench.results import save_figure_atomically, write_file_atomically
from offirl_bench.tasks import get_task
from offirl_bench.threads import ProgressBar

CSV_FIELDS = ["policy", "policy_return", "discount", "generator_loss", "updates", "mmd", "reference_mmd"]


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
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    env = gym.make(env_id)
    pairs = []
    for i, start in enumerate(starts):
        env.reset(seed=seed * 100_003 + i)
        set_state_from_obs(env, start)
        horizon = rng.geometric(1 - discount)
        obs, pair = start, None
        for _ in range(horizon):
            obs, _, terminated, truncated, _ = env.step(_sample(actor, obs))
            pair = (obs, _sample(actor, obs))
            if terminated or truncated:
                break
        pairs.append(np.concatenate(pair))
    env.close()
    return np.asarray(pairs)


def _sample(actor, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return actor.sample(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0][0].numpy()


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
) -> Path:
    """Train Idle for every (policy, discount, generator loss), writing ``<task>.csv`` and ``<task>.png``."""
    task = get_task(task_id)
    data = load_offline_data(task).all()
    real = {
        "obs": torch.as_tensor(data.obs),
        "action": torch.as_tensor(data.action),
        "next_obs": torch.as_tensor(data.next_obs),
        "done": torch.as_tensor(data.terminated, dtype=torch.float32),
    }
    scale = np.concatenate([data.obs.std(0), data.action.std(0)]) + 1e-6
    rng = np.random.default_rng(seed)
    start_states = data.obs[rng.choice(len(data.obs), starts, replace=False)]
    rows = []
    for policy in policies:
        actor, _ = load_actor(policy["path"])
        for discount in discounts:
            truth = real_future_pairs(task.env_id, actor, start_states, discount, seed) / scale
            second = real_future_pairs(task.env_id, actor, start_states, discount, seed + 1) / scale
            reference = mmd_squared(truth, second)
            for loss in generator_losses:
                rows += _train_and_measure(
                    real,
                    actor,
                    policy,
                    discount,
                    loss,
                    truth,
                    reference,
                    start_states,
                    scale,
                    updates,
                    eval_every,
                    seed,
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


def _train_and_measure(
    real, actor, policy, discount, loss, truth, reference, start_states, scale, updates, eval_every, seed
) -> list[dict]:
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    idle = make_idle(real, IdleConfig(discount=discount, generator_loss=loss))

    def policy_sample(states):
        with torch.no_grad():
            return actor.sample(states)[0]

    starts_t = torch.as_tensor(start_states)
    rows = []
    bar = ProgressBar(total=updates, desc=f"Idle {policy['name']} g={discount} {loss}", mininterval=5)
    for step in range(updates + 1):
        if step % eval_every == 0:
            s_plus, a_plus = idle.generate(starts_t, generator)
            generated = torch.cat([s_plus, a_plus], -1).numpy() / scale
            rows.append(
                {
                    "policy": policy["name"],
                    "policy_return": policy["return"],
                    "discount": discount,
                    "generator_loss": loss,
                    "updates": step,
                    "mmd": mmd_squared(generated, truth),
                    "reference_mmd": reference,
                }
            )
        if step < updates:
            idle.update(idle_batch(real, 256, generator), policy_sample, generator)
            bar.update(1)
    bar.close()
    return rows


def plot(rows: list[dict], path: Path, task_id: str) -> None:
    """MMD against Idle updates, one panel per (discount, generator loss), reference levels dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(r["discount"], r["generator_loss"]) for r in rows})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (discount, loss) in zip(axes[0], panels):
        for k, name in enumerate(sorted({r["policy"] for r in rows})):
            series = [
                r for r in rows if r["policy"] == name and r["discount"] == discount and r["generator_loss"] == loss
            ]
            colour = f"C{k}"
            ax.plot(
                [r["updates"] for r in series],
                [r["mmd"] for r in series],
                color=colour,
                label=f"{name} (return {series[0]['policy_return']:.0f})",
            )
            ax.axhline(series[0]["reference_mmd"], color=colour, ls="--", lw=0.8)
        ax.set(title=f"g = {discount}, G: {loss}", xlabel="Idle updates", ylabel="MMD² (generated vs real)")
        ax.set_yscale("symlog", linthresh=1e-3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"Idle on {task_id}: dashed = two independent real sample sets")
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)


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
    add_threads_option(p)
    p.set_defaults(func=_cmd)


def _cmd(args) -> None:
    if args.updates < 1 or args.eval_every < 1 or args.starts < 2 or args.seed < 0:
        raise UserError("idle-mmd needs --updates and --eval-every >= 1, --starts >= 2 and --seed >= 0")
    if any(not 0 <= d < 1 for d in args.discount):
        raise UserError(f"--discount takes values in [0, 1), got {' '.join(map(str, args.discount))}")
    set_threads(args)
    policies = idle_policies(get_task(args.task).id.split("-")[0])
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
    )
    print(f"wrote {path} and {path.with_suffix('.png')}")
