"""Run records: one JSON file per (task, agent, config, seed), written atomically."""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import platform
import re
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from offirl_bench.errors import UserError

SCHEMA_VERSION = 1
DEFAULT_RESULTS_DIR = Path("runs") / "results"
"""Where ``eval`` writes by default: a user's own runs never overwrite the published ones."""
LEADERBOARD_RESULTS_DIR = Path("leaderboard") / "results"
"""The published run records that ``offirl-bench leaderboard`` reads by default."""
REQUIRED_KEYS = (
    "schema_version",
    "agent",
    "task",
    "seed",
    "budget",
    "config",
    "uses_true_reward",
    "final",
    "datasets",
    "versions",
    "wall_s",
)


def run_label(agent: str, budget: str, identity: dict) -> str:
    """The folder name of a run's row: the agent, its budget unless standard, and any changed config fields."""
    label = agent if budget == "standard" else f"{agent}@{budget}"
    label += "".join(f"+{k}={v:g}" if isinstance(v, float) else f"+{k}={v}" for k, v in sorted(identity.items()))
    return path_safe(label)


def path_safe(name: str) -> str:
    """``name`` with every character that could leave a folder or break a Markdown table replaced by ``_``
    (letters, digits and ``. _ - + = @`` stay; ``..`` never does)."""
    safe = re.sub(r"[^A-Za-z0-9._\-+=@]", "_", name)
    return re.sub(r"\.\.+", "_", safe).lstrip(".") or "_"


def record_path(out_dir: Path, task: str, label: str, seed: int) -> Path:
    """``<out>/<task>/<label>/seed-<n>.json``."""
    return Path(out_dir) / task / label / f"seed-{seed}.json"


def write_record(path: Path, record: dict) -> Path:
    """Write a run record to a temporary file, then rename it into place."""
    return write_file_atomically(path, json.dumps(finite_or_none(record), indent=2, allow_nan=False) + "\n")


def finite_or_none(value):
    """``value`` with every NaN or infinity (at any depth) replaced by ``None``: JSON has no such numbers, and a
    record must not be lost because one of its numbers is not one."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    return value


def write_file_atomically(path: Path, content: bytes | str) -> Path:
    """Write ``content`` to a temporary name unique to this process beside ``path``, then rename it into place:
    a reader sees the old file or the new one, never half of one, and two processes never share a temporary."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(content.encode() if isinstance(content, str) else content)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def save_torch_atomically(state, path: Path) -> Path:
    """``torch.save`` of ``state`` to ``path``, atomically (see :func:`write_file_atomically`)."""
    import torch

    buffer = io.BytesIO()
    torch.save(state, buffer)
    return write_file_atomically(path, buffer.getvalue())


def save_figure_atomically(fig, path: Path, dpi: int = 120) -> Path:
    """A matplotlib figure saved as PNG to ``path``, atomically."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return write_file_atomically(path, buffer.getvalue())


def read_records(results_dir: Path) -> list[dict]:
    """Every run record under ``results_dir`` (files that are not run records are skipped)."""
    records = []
    for path in sorted(Path(results_dir).rglob("seed-*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(record, dict) and all(k in record for k in REQUIRED_KEYS):
            records.append(record)
    return records


def package_versions() -> dict:
    """Versions of Python and the packages a result depends on, and the suite's git commit."""
    versions = {"python": platform.python_version()}
    for name in ("torch", "gymnasium", "mujoco", "minari", "numpy", "offirl-bench"):
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    versions["git_commit"] = git_commit()
    if versions["git_commit"] and versions["git_commit"].endswith("+dirty"):
        versions["git_diff_sha256"] = git_diff_sha256()
    return versions


def git_diff_sha256() -> str | None:
    """SHA-256 of ``git diff HEAD`` of the suite's checkout: which uncommitted code made a run."""
    root = Path(__file__).resolve().parent.parent
    try:
        diff = subprocess.run(["git", "diff", "HEAD"], cwd=root, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return hashlib.sha256(diff).hexdigest()


def check_publishable(out_dir: Path) -> None:
    """Refuse to write into the published results (``leaderboard/results``) from a checkout with uncommitted
    changes: a published record must name the commit that made it."""
    published = (Path.cwd() / LEADERBOARD_RESULTS_DIR).resolve()
    target = Path(out_dir).resolve()
    if (target == published or published in target.parents) and (git_commit() or "").endswith("+dirty"):
        raise UserError(
            f"{out_dir} holds the published runs and this checkout has uncommitted changes; "
            "commit them first (or pick another --out)"
        )


def git_commit() -> str | None:
    """The commit of the suite's checkout, with ``+dirty`` if it has uncommitted changes; ``None`` outside git."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit + ("+dirty" if dirty else "")
