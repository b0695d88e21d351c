"""Agent configs: one dataclass per agent, named budgets, and type-checked ``--set key=value`` overrides.

A config dataclass documents each field with a docstring right below it (as
CleanRL does); :func:`field_docs` reads those for ``offirl-bench agents --show``.
Budgets are a class attribute ``BUDGETS = {"smoke": {...}, "standard": {...},
"paper": {...}}`` mapping each budget to the fields it changes from the defaults;
``ENV_BUDGETS = {"standard": {"Ant": {...}}}`` adds the fields a budget sets for one
environment family only (as the paper sets COMBO's beta per environment).
Valid ranges are a class attribute ``BOUNDS = {"lr": POSITIVE, ...}`` (merged along
the class's bases); every number must also be finite. A config is checked when it is
made, before any work starts.

A field may itself be a config dataclass (``CameronConfig.idle: IdleConfig``): its
fields are named with a dot everywhere (``--set idle.lr=3e-4``, budgets, run
identities, ``agents --show``), and each is checked against its own class's bounds.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import difflib
import inspect
import math
import textwrap
import typing

from offirl_bench.errors import UserError

BUDGET_NAMES = ("smoke", "standard", "paper")


@dataclasses.dataclass(frozen=True)
class Bound:
    """A valid range for a numeric config field (``None``: unbounded on that side)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def admits(self, value: float) -> bool:
        """Whether ``value`` lies in the range."""
        above = self.low is None or (value > self.low if self.low_open else value >= self.low)
        below = self.high is None or (value < self.high if self.high_open else value <= self.high)
        return above and below

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        if self.low is None:
            return f"{'<' if self.high_open else '<='} {self.high:g}"
        return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"


POSITIVE = Bound(0, low_open=True)
NON_NEGATIVE = Bound(0)
AT_LEAST_ONE = Bound(1)
FRACTION = Bound(0, 1)
DISCOUNT = Bound(0, 1, high_open=True)
BOOKKEEPING_FIELDS = (
    "log_every",
    "checkpoint_every",
    "eval_every",
    "model_estimate_starts",
    "model_estimate_horizon",
)
"""Fields that change how a run is watched, not what it learns: they never make a run a row of its own."""


def budgets_of(config_cls: type) -> dict[str, dict]:
    """The named budgets of a config class (without ``BUDGETS``, each of :data:`BUDGET_NAMES` is the defaults)."""
    return dict(getattr(config_cls, "BUDGETS", dict.fromkeys(BUDGET_NAMES, {})))


def env_budgets_of(config_cls: type) -> dict[str, dict[str, dict]]:
    """The fields each budget sets for one environment family only: ``{budget: {family: {field: value}}}``."""
    return dict(getattr(config_cls, "ENV_BUDGETS", {}))


def budget_values(config_cls: type, budget: str, env: str | None = None) -> dict:
    """The fields a named budget sets, with those it sets for the environment family ``env`` (``Hopper``,
    ``Ant``, ...; ``None``: none of the per-environment ones)."""
    budgets = budgets_of(config_cls)
    if budget not in budgets:
        raise UserError(f"unknown budget {budget!r} for {config_cls.__name__}; choose from {', '.join(budgets)}")
    return {**budgets[budget], **env_budgets_of(config_cls).get(budget, {}).get(env, {})}


def make_config(config_cls: type, budget: str = "standard", overrides: list[str] | None = None, env: str | None = None):
    """A config from a named budget (with its values for the environment family ``env``) plus ``key=value``
    overrides, each value checked against its field's type."""
    values = budget_values(config_cls, budget, env)
    values.update(parse_overrides(config_cls, overrides or []))
    return check_config(with_values(config_cls(), values))


def added_defaults(config_cls: type, prefix: str = "") -> dict[str, object]:
    """Fields added to the config after runs were made, whose default is what the code did before they existed,
    by dotted name: a class attribute ``ADDED_DEFAULTS = {"field": default}`` of the class or its nested configs.
    A record that lacks one of them ran with that default."""
    types = typing.get_type_hints(config_cls)
    defaults = {prefix + name: value for name, value in getattr(config_cls, "ADDED_DEFAULTS", {}).items()}
    for f in dataclasses.fields(config_cls):
        if isinstance(types[f.name], type) and dataclasses.is_dataclass(types[f.name]):
            defaults.update(added_defaults(types[f.name], f"{prefix}{f.name}."))
    return defaults


def with_added_defaults(values: dict, config_cls: type) -> dict:
    """A record's config ``values`` (as ``dataclasses.asdict`` wrote it) with each of ``config_cls``'s
    :func:`added_defaults` that it lacks set to that default."""
    values = copy.deepcopy(values)
    for key, default in added_defaults(config_cls).items():
        *heads, name = key.split(".")
        nested = values
        for head in heads:
            nested = nested.get(head)
            if not isinstance(nested, dict):
                break
        else:
            nested.setdefault(name, default)
    return values


def leaf_fields(config_cls: type, prefix: str = "") -> dict[str, tuple[type, str, object]]:
    """Every settable field by dotted name, with the class that owns it, its own name and its type annotation."""
    types = typing.get_type_hints(config_cls)
    leaves: dict[str, tuple[type, str, object]] = {}
    for f in dataclasses.fields(config_cls):
        if isinstance(types[f.name], type) and dataclasses.is_dataclass(types[f.name]):
            leaves.update(leaf_fields(types[f.name], f"{prefix}{f.name}."))
        else:
            leaves[prefix + f.name] = (config_cls, f.name, types[f.name])
    return leaves


def leaf_values(config, prefix: str = "") -> dict[str, object]:
    """Every field's value by dotted name."""
    values: dict[str, object] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            values.update(leaf_values(value, f"{prefix}{f.name}."))
        else:
            values[prefix + f.name] = value
    return values


def with_values(config, values: dict[str, object]):
    """A copy of ``config`` with the dotted field names in ``values`` set."""
    direct: dict[str, object] = {}
    nested: dict[str, dict[str, object]] = {}
    for key, value in values.items():
        head, dot, rest = key.partition(".")
        if dot:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[key] = value
    for head, inner in nested.items():
        direct[head] = with_values(getattr(config, head), inner)
    return dataclasses.replace(config, **direct)


def config_from_dict(config_cls: type, values: dict):
    """The config that ``dataclasses.asdict`` turned into ``values`` (nested configs rebuilt as their classes)."""
    types = typing.get_type_hints(config_cls)
    fields = {}
    for key, value in values.items():
        kind = types.get(key)
        nested = isinstance(kind, type) and dataclasses.is_dataclass(kind)
        fields[key] = config_from_dict(kind, value) if nested else value
    return config_cls(**fields)


def bounds_of(config_cls: type) -> dict[str, Bound]:
    """The valid ranges of a config class's fields, its bases' first."""
    bounds: dict[str, Bound] = {}
    for cls in reversed(config_cls.__mro__):
        bounds.update(cls.__dict__.get("BOUNDS", {}))
    return bounds


def ablation_groups(config_cls: type) -> dict[str, tuple[str, ...]]:
    """The config's named groups of ablation fields (a class attribute ``ABLATIONS = {"title": ("f_A", ...)}``,
    merged along the MRO): runs that set one of them are shown beside the base row in an ablation section."""
    groups: dict[str, tuple[str, ...]] = {}
    for cls in reversed(config_cls.__mro__):
        groups.update(cls.__dict__.get("ABLATIONS", {}))
    return groups


def check_config(config):
    """``config`` if every number in it is finite and within its field's bounds, else a one-line error."""
    leaves = leaf_fields(type(config))
    for key, value in leaf_values(config).items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if not math.isfinite(value):
            raise UserError(f"bad value {value!r} for {key}: must be a finite number")
        owner, name, _ = leaves[key]
        bound = bounds_of(owner).get(name)
        if bound is not None and not bound.admits(value):
            raise UserError(f"bad value {value!r} for {key}: must be {bound}")
    return config


def parse_overrides(config_cls: type, overrides: list[str]) -> dict:
    """Turn ``["key=value", ...]`` into typed field values (dotted keys for nested configs), rejecting unknown keys
    and bad values."""
    leaves = leaf_fields(config_cls)
    names = list(leaves)
    values = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise UserError(f"--set takes key=value, got {item!r}")
        if key not in names:
            nested = [name for name in names if name.endswith("." + key)]  # lr -> learner.lr, dynamics.lr
            close = nested or difflib.get_close_matches(key, names, n=1)
            hint = f"; did you mean {' or '.join(close)}?" if close else f"; fields: {', '.join(names)}"
            raise UserError(f"unknown config key {key!r} for {config_cls.__name__}{hint}")
        values[key] = parse_value(key, raw, leaves[key][2])
    return values


def parse_value(key: str, raw: str, annotation) -> object:
    """Parse one override value as ``annotation`` (bool, int, float, str, a ``Literal`` of strings, or an optional
    of one)."""
    if typing.get_origin(annotation) is typing.Literal:
        choices = typing.get_args(annotation)
        if raw not in choices:
            raise UserError(f"bad value {raw!r} for {key}: choose from {', '.join(choices)}")
        return raw
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if raw.lower() == "none":
            return None
        annotation = args[0]
    try:
        if annotation is bool:
            if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(raw)
            return raw.lower() in ("true", "1", "yes")
        if annotation is int:
            return int(raw)
        if annotation is float:
            return float(raw)
        if annotation is str:
            return raw
    except ValueError:
        raise UserError(f"bad value {raw!r} for {key}: expected {annotation.__name__}") from None
    raise UserError(f"config key {key} has type {annotation}, which --set cannot parse")


def config_identity(config, budget: str, env: str | None = None) -> dict:
    """The fields that differ from the budget's own values for the environment family ``env``: what makes a run a
    distinct leaderboard row."""
    reference = leaf_values(make_config(type(config), budget, env=env))
    return {
        key: value
        for key, value in leaf_values(config).items()
        if key not in BOOKKEEPING_FIELDS and value != reference[key]
    }


def field_docs(config_cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (and of the dataclasses it extends), by dotted field name."""
    docs: dict[str, str] = {}
    for key, (owner, name, _) in leaf_fields(config_cls).items():
        own: dict[str, str] = {}
        for cls in reversed(owner.__mro__[:-1]):
            own.update(_own_field_docs(cls))
        docs[key] = own.get(name, "")
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs
