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
POLICY_WORKDIR = Path.home() / ".cache" / "offirl-bench" / "policies"
"""Where ``datasets train-policy`` keeps its runs, one folder per environment."""

REQUIRED_KEYS = (
    "schema_version",
    "agent",
    "task",
    "env_id",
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


def record_problem(record) -> str | None:
    """What makes ``record`` not a valid run record (the one schema the runner writes and the leaderboard reads),
    or ``None``."""
    if not isinstance(record, dict):
        return "not a JSON object"
    missing = [k for k in REQUIRED_KEYS if k not in record]
    if missing:
        return f"missing {', '.join(missing)}"
    checks = {
        "schema_version": isinstance(record["schema_version"], int) and not isinstance(record["schema_version"], bool),
        "agent": isinstance(record["agent"], str) and bool(record["agent"]),
        "task": isinstance(record["task"], str) and bool(re.fullmatch(r"[A-Za-z0-9._\-]+", record["task"])),
        "seed": isinstance(record["seed"], int) and not isinstance(record["seed"], bool) and record["seed"] >= 0,
        "budget": isinstance(record["budget"], str),
        "config": isinstance(record["config"], dict),
        "uses_true_reward": isinstance(record["uses_true_reward"], bool),
        "final": isinstance(record["final"], dict) and _finite_number(record["final"].get("normalized_score")),
        "datasets": isinstance(record["datasets"], dict),
        "label": isinstance(record.get("label", record["agent"]), str),
    }
    bad = [k for k, ok in checks.items() if not ok]
    return f"bad {', '.join(bad)}" if bad else None


def _finite_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def data_mismatch(record: dict) -> bool:
    """Whether the record's data differed from the manifest (a reduced copy, or a changed build)."""
    return any(isinstance(d, dict) and d.get("matches_manifest") is False for d in record["datasets"].values())


def read_records(results_dir: Path, skipped: list | None = None) -> list[dict]:
    """Every valid run record under ``results_dir``; each ``seed-*.json`` that is not one is appended to
    ``skipped`` as ``(path, why)``."""
    records = []
    for path in sorted(Path(results_dir).rglob("seed-*.json")):
        record, problem = read_record_file(path)
        if problem is None:
            records.append(record)
        elif skipped is not None:
            skipped.append((path, problem))
    return records


def read_record_file(path: Path) -> tuple[dict | None, str | None]:
    """The run record in ``path`` and ``None``, or what makes the file not one (``unreadable (...)`` or
    :func:`record_problem`'s answer)."""
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"unreadable ({type(exc).__name__})"
    return record, record_problem(record)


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


CPU_FEATURES = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
"""The vector units that set a CPU's speed on the suite's small matrix products (float32 and bfloat16)."""


def machine_facts(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """What a run's wall time was measured on: the CPU's model, its logical CPUs, which of :data:`CPU_FEATURES` it
    has, and torch's threads when this is called (``--threads auto`` may change them later). The shared machines
    this suite is timed on change CPU from day to day: the standard learner update has measured 24-55 updates/s at
    two quiet threads on different days, and bfloat16 runs 1.6x faster than float32 on one CPU and 10x slower on
    another (README, ``offirl-bench bench``)."""
    import torch

    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = cpuinfo.read_text()
    except OSError:
        text = ""
    for line in text.split("\n\n")[0].splitlines():  # the first processor's block
        key, _, value = (part.strip() for part in line.partition(":"))
        if key == "model name" and value:
            model = value
        elif key == "flags":
            flags = set(value.split())
    return {
        "cpu": model,
        "logical_cpus": os.cpu_count(),
        "cpu_features": [f for f in CPU_FEATURES if f in flags],
        "torch_threads": torch.get_num_threads(),
    }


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
