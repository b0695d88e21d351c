"""Train a task's dynamics ensemble in float32 and with bfloat16 hidden layers (same data, seed and holdout),
then print each one's holdout MSE and open-loop model error against the real simulator, step by step.
Usage: python -m baselines.experiments.dynamics_precision hopper-mixed [--seed 0]

The evidence behind ``dynamics.precision=bfloat16`` (README, "bench"); ensembles come from and go to the cache.
"""

import argparse
import json

import torch

from baselines.combo import ComboConfig
from baselines.dynamics import PRECISIONS, cached_dynamics, rollout_error
from offirl_bench.config import make_config
from offirl_bench.data import load_offline_data
from offirl_bench.tasks import get_task


def main(task_id: str, seed: int) -> None:
    """One JSON line per precision: holdout MSE, epochs, training seconds, model error by rollout step."""
    torch.set_num_threads(1)
    data = load_offline_data(get_task(task_id))
    everything = data.all()
    for precision in PRECISIONS:
        config = make_config(ComboConfig, "standard", [f"dynamics.precision={precision}"])
        model, report = cached_dynamics(everything, data.env_id, config.dynamics, False, seed, torch.device("cpu"))
        error = rollout_error(model, everything, data.env_id, starts=config.model_error_starts, seed=seed)
        print(
            json.dumps(
                {
                    "precision": precision,
                    "holdout_mse": report["holdout_mse"],
                    "epochs": report["epochs"],
                    "train_s": report["train_s"],
                    "cached": report["cached"],
                    "mse_by_step": error["mse_by_step"],
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.task, args.seed)
