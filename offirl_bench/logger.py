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
import io
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import torch

from offirl_bench.errors import UserError
from offirl_bench.results import save_torch_atomically, write_file_atomically
from offirl_bench.threads import ProgressBar


class Logger:
    """Writes ``metrics-<section>.csv`` and ``checkpoint.pt`` under ``run_dir``.

    Every metrics file is rewritten atomically when a row is added, with a header that grows when a later row
    brings a new metric. A checkpoint remembers how many rows each file had and the training time so far, so a
    resumed run drops the rows logged after its checkpoint (they are logged again) and sums its pieces' time.
    """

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
        self._rows: dict[str, list[dict]] = {}
        self._tensorboard = _tensorboard_writer(self.run_dir) if tensorboard else None
        self._evaluate_policy: Callable[[], dict] | None = None
        self._eval_every = 0
        self._started = time.perf_counter()
        self._earlier_train_s = 0.0

    def watch(self, evaluate_policy: Callable[[], dict], every: int) -> None:
        """Evaluate the policy with ``evaluate_policy()`` every ``every`` learner updates (0: never)."""
        self._evaluate_policy, self._eval_every = evaluate_policy, every

    def log(self, step: int, metrics: dict, section: str = "train") -> None:
        """Append one row of metrics (numbers or one-element tensors) at ``step``; a ``train`` row may also
        take a learning-curve point (see the module's docstring)."""
        self._write_row(section, step, metrics)
        if section == "train" and self._evaluate_policy is not None and self._eval_every > 0:
            done = [row["step"] for row in self._section("curve")]
            if step >= (max(done, default=0) // self._eval_every + 1) * self._eval_every:
                self._write_row("curve", step, self._evaluate_policy())

    def _section(self, section: str) -> list[dict]:
        if section not in self._rows:
            self._rows[section] = _read_rows(self._csv(section)) if self.resume else []
        return self._rows[section]

    def _csv(self, section: str) -> Path:
        return self.run_dir / f"metrics-{section}.csv"

    def _write_row(self, section: str, step: int, metrics: dict) -> None:
        row = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        self._section(section).append(row)
        self._flush(section)
        if self._tensorboard is not None:
            for key, value in row.items():
                if key != "step":
                    self._tensorboard.add_scalar(f"{section}/{key}", value, row["step"])

    def _flush(self, section: str) -> None:
        rows = self._section(section)
        fieldnames = list(dict.fromkeys(key for row in rows for key in row))
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=fieldnames, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        write_file_atomically(self._csv(section), text.getvalue())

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

    def train_s(self) -> float:
        """Seconds of training in this run, the earlier pieces of a resumed run included."""
        return self._earlier_train_s + time.perf_counter() - self._started

    def save_checkpoint(self, state: dict) -> None:
        """Write a resumable checkpoint atomically (tensors, numbers, strings, lists, dicts)."""
        rows = {section: len(self._section(section)) for section in self._rows}
        save_torch_atomically({"agent": state, "metrics_rows": rows, "train_s": self.train_s()}, self.checkpoint_path)

    def load_checkpoint(self) -> dict | None:
        """The last checkpoint when resuming, else ``None``; an unreadable one is a one-line error."""
        if not self.resume or not self.checkpoint_path.exists():
            self._rows = {}
            return None
        try:
            blob = torch.load(self.checkpoint_path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise UserError(f"cannot read checkpoint {self.checkpoint_path}: {type(exc).__name__}") from exc
        if not (isinstance(blob, dict) and "agent" in blob and "metrics_rows" in blob):
            return blob  # written before checkpoints carried the logger's state
        for path in self.run_dir.glob("metrics-*.csv"):
            section = path.stem.removeprefix("metrics-")
            del self._section(section)[blob["metrics_rows"].get(section, 0) :]
            self._flush(section)
        self._earlier_train_s = blob["train_s"]
        return blob["agent"]

    @contextmanager
    def restoring(self):
        """Around restoring an agent from :meth:`load_checkpoint`'s answer: a checkpoint that does not fit the
        agent (written by another version of it) becomes a one-line error, and the run folder stays as it is."""
        try:
            yield
        except (KeyError, RuntimeError, ValueError) as exc:
            detail = " ".join(str(exc).split())[:200]
            raise UserError(
                f"checkpoint {self.checkpoint_path} does not fit this version of the agent ({type(exc).__name__}: "
                f"{detail}); continue it with the version that wrote it, or run without --resume to start afresh"
            ) from exc

    def close(self) -> None:
        """Close the TensorBoard writer (the CSV files are complete after every row)."""
        if self._tensorboard is not None:
            self._tensorboard.close()


def read_metrics(run_dir: Path, section: str) -> list[dict]:
    """The rows of ``metrics-<section>.csv`` as numbers, one per step (a step logged twice keeps its last row);
    ``[]`` if there is none."""
    rows = {row["step"]: row for row in _read_rows(Path(run_dir) / f"metrics-{section}.csv")}
    return [rows[step] for step in sorted(rows)]


def _read_rows(path: Path) -> list[dict]:
    """Every row of a metrics CSV, in file order, as numbers (an empty cell is left out)."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = [{k: float(v) for k, v in raw.items() if k and v not in ("", None)} for raw in csv.DictReader(f)]
    return [{**row, "step": int(row["step"])} for row in rows if "step" in row]


def _tensorboard_writer(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise UserError("--tensorboard needs the tensorboard package: pip install 'offirl-bench[tensorboard]'") from exc
    return SummaryWriter(log_dir=str(run_dir / "tensorboard"))
