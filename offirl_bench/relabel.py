"""Give a finished run the row its resolved config has under the agent's budgets as they are now.

A run's row (its label, and the folder its record sits in) is named when it runs: the agent, the budget, and the
fields that differ from that budget's values then. When a budget later adopts values a run had set with ``--set``,
that run is, field for field, a run of the new budget, yet its label still lists those fields.
:func:`plan_relabelling` and :func:`relabel` copy such a run to the row it has today. The record keeps its
``versions`` (the code that made it) and gains ``relabelled_from``; the old record stays where it was.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from offirl_bench.agents import config_class, resolve_agent
from offirl_bench.config import check_config, config_from_dict, config_identity, with_added_defaults
from offirl_bench.errors import UserError
from offirl_bench.results import read_record_file, record_path, run_label, write_record
from offirl_bench.runner import agent_name
from offirl_bench.tasks import env_family

LOCAL_ONLY = ("*.pt", "run.lock", "tensorboard", "*.tmp", "eval.log")
"""What of a run's folder is not copied: weights, checkpoints and the lock stay with the original run."""


@dataclasses.dataclass(frozen=True)
class Relabelling:
    """One run's copy, decided before anything is written: the record as read, where it goes and its new row."""

    source: Path
    record: dict
    target: Path
    label: str
    identity: dict


def plan_relabelling(record_file: Path, out_dir: Path) -> Relabelling:
    """Where the run of ``record_file`` goes under ``out_dir``: its row as the agent's budgets name it today.
    Refuses, in one line, a record that is not one, an agent or budget that no longer resolves, a config whose
    fields are not the agent's config's fields now, a row that has not changed, and a target that exists."""
    record = read_record(record_file)
    spec = record.get("agent_spec", record["agent"])
    config = config_of_record(record, config_class(resolve_agent(spec)), record_file)
    identity = config_identity(config, record["budget"], env_family(record["env_id"]))
    label = run_label(agent_name(spec), record["budget"], identity)
    if label == record.get("label", record["agent"]):
        raise UserError(f"{record_file}: its row is {label} under today's budgets too; nothing to relabel")
    target = record_path(out_dir, record["task"], label, record["seed"])
    if target.exists():
        raise UserError(f"{target} exists; relabelling never replaces a record")
    return Relabelling(Path(record_file), record, target, label, identity)


def relabel(plan: Relabelling) -> Path:
    """Copy the planned run (the record and its run folder, weights aside); returns the new record's path."""
    run_dir = plan.source.with_suffix("")
    if run_dir.is_dir():
        shutil.copytree(run_dir, plan.target.with_suffix(""), ignore=shutil.ignore_patterns(*LOCAL_ONLY))
    relabelled = {"label": plan.record.get("label", plan.record["agent"]), "record": str(plan.source)}
    record = {**plan.record, "label": plan.label, "config_identity": plan.identity, "relabelled_from": relabelled}
    return write_record(plan.target, record)


def read_record(path: Path) -> dict:
    """The run record in ``path``, or a one-line error saying why it is not one."""
    record, problem = read_record_file(path)
    if problem:
        what = "cannot read the run record" if record is None else "not a run record"
        raise UserError(f"{path}: {what}: {problem}")
    return record


def config_of_record(record: dict, config_cls: type, path: Path):
    """The record's resolved config as a ``config_cls``; a one-line error unless its fields are exactly the
    class's fields now (a field added since the run would otherwise take today's default, which the run may not
    have had), apart from fields added with a default that is the code before them (:func:`with_added_defaults`)."""
    values = with_added_defaults(record["config"], config_cls)
    try:
        config = config_from_dict(config_cls, values)
    except TypeError as exc:
        raise UserError(f"{path}: its config does not fit {config_cls.__name__} today ({exc})") from None
    if json.loads(json.dumps(dataclasses.asdict(config))) != values:
        raise UserError(f"{path}: its config lacks fields {config_cls.__name__} has today, so its row is unknown")
    return check_config(config)
