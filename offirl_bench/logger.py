"""The logger an agent is handed: metrics to CSV (and TensorBoard, optionally),
progress bars, resumable checkpoints in the run's folder, and the learning curve.

The learning curve needs nothing from an agent beyond logging its training metrics: the runner hands the
logger an evaluation of the agent's current policy (:meth:`Logger.watch`), and every time a row of the
``train`` section is logged at or past the next multiple of ``eval_every`` updates, the logger evaluates the
policy and appends a row to ``metrics-curve.csv``. ``step`` in the ``train`` section is read as the agent's
learner-update count. An agent that never logs ``train`` rows gets a final score and no curve.
"""

from __future__ import annotations

import csv
import os
import sys
from collections.abc import Callable
from pathlib import Path

import torch

from offirl_bench.errors import UserError
from offirl_bench.threads import ProgressBar


class Logger:
    """Writes ``metrics-<section>.csv`` and ``checkpoint.pt`` under ``run_dir``."""

    def __init__(
        self,
        run_dir: Path,
        resume: bool = False,
        tensorboard: bool = False,
        quiet: bool = False,
        use_cache: bool = True,
    ):
        self.run_dir = Path(run_dir)
        self.use_cache = use_cache
        """Whether agents may reuse cached artefacts (a trained dynamics ensemble) across runs."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.resume = resume
        self.quiet = quiet
        self._writers: dict[str, tuple] = {}
        self._tensorboard = _tensorboard_writer(self.run_dir) if tensorboard else None
        self._evaluate_policy: Callable[[], dict] | None = None
        self._eval_every = 0
        self._next_curve_point = 0

    def watch(self, evaluate_policy: Callable[[], dict], every: int) -> None:
        """Evaluate the policy with ``evaluate_policy()`` every ``every`` learner updates (0: never)."""
        self._evaluate_policy, self._eval_every = evaluate_policy, every
        done = [row["step"] for row in read_metrics(self.run_dir, "curve")] if self.resume else []
        self._next_curve_point = (max(done, default=0) // every + 1) * every if every > 0 else 0

    def log(self, step: int, metrics: dict, section: str = "train") -> None:
        """Append one row of metrics (numbers or one-element tensors) at ``step``; a ``train`` row may also
        take a learning-curve point (see the module's docstring)."""
        self._write_row(section, step, metrics)
        if section == "train" and self._evaluate_policy is not None and 0 < self._next_curve_point <= step:
            self._write_row("curve", step, self._evaluate_policy())
            self._next_curve_point = (step // self._eval_every + 1) * self._eval_every

    def _write_row(self, section: str, step: int, metrics: dict) -> None:
        row = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        writer, handle = self._writer(section, list(row))
        writer.writerow({k: row.get(k, "") for k in writer.fieldnames})
        handle.flush()
        if self._tensorboard is not None:
            for key, value in row.items():
                if key != "step":
                    self._tensorboard.add_scalar(f"{section}/{key}", value, row["step"])

    def _writer(self, section: str, fieldnames: list[str]):
        if section not in self._writers:
            path = self.run_dir / f"metrics-{section}.csv"
            if path.exists() and self.resume:
                with path.open() as f:
                    fieldnames = next(csv.reader(f), fieldnames)
                handle = path.open("a", newline="")
                writer = csv.DictWriter(handle, fieldnames=fieldnames, extrasaction="ignore")
            else:
                handle = path.open("w", newline="")
                writer = csv.DictWriter(handle, fieldnames=fieldnames, extrasaction="ignore")
                writer.writeheader()
            self._writers[section] = (writer, handle)
        return self._writers[section]

    def progress(self, total: int, desc: str, initial: int = 0) -> ProgressBar:
        """A progress bar for a long loop (quiet in tests); its updates also let ``--threads auto`` follow the load."""
        return ProgressBar(
            total=total,
            initial=initial,
            desc=desc,
            disable=self.quiet,
            dynamic_ncols=True,
            mininterval=1.0 if sys.stderr.isatty() else 30.0,
            file=sys.stderr,
        )

    @property
    def checkpoint_path(self) -> Path:
        """Where the run's resumable checkpoint lives."""
        return self.run_dir / "checkpoint.pt"

    def save_checkpoint(self, state: dict) -> None:
        """Write a resumable checkpoint atomically (tensors, numbers, strings, lists, dicts)."""
        tmp = self.checkpoint_path.with_name(f".checkpoint.{os.getpid()}.tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.checkpoint_path)

    def load_checkpoint(self) -> dict | None:
        """The last checkpoint when resuming, else ``None``; an unreadable one is a one-line error."""
        if not self.resume or not self.checkpoint_path.exists():
            return None
        try:
            return torch.load(self.checkpoint_path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise UserError(f"cannot read checkpoint {self.checkpoint_path}: {type(exc).__name__}") from exc

    def close(self) -> None:
        """Flush and close every file."""
        for _, handle in self._writers.values():
            handle.close()
        self._writers.clear()
        if self._tensorboard is not None:
            self._tensorboard.close()


def read_metrics(run_dir: Path, section: str) -> list[dict]:
    """The rows of ``metrics-<section>.csv`` as numbers, one per step (a step logged twice, as a resumed run may,
    keeps its last row); ``[]`` if there is none."""
    path = Path(run_dir) / f"metrics-{section}.csv"
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = {}
        for raw in csv.DictReader(f):
            row = {k: float(v) for k, v in raw.items() if k and v not in ("", None)}
            if "step" in row:
                row["step"] = int(row["step"])
                rows[row["step"]] = row
    return [rows[step] for step in sorted(rows)]


def _tensorboard_writer(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise UserError("--tensorboard needs the tensorboard package: pip install 'offirl-bench[tensorboard]'") from exc
    return SummaryWriter(log_dir=str(run_dir / "tensorboard"))
