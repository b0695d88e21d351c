"""Regenerates ``LEADERBOARD.md`` and its figures from run records alone.

Per task: mean and standard deviation of the normalised score over seeds.
Per environment and overall: the interquartile mean with a 95% stratified
bootstrap interval, computed with rliable (Agarwal et al. 2021).
"""

from __future__ import annotations

import dataclasses
import sys
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from offirl_bench.agents import config_class, resolve_agent
from offirl_bench.config import BOOKKEEPING_FIELDS, ablation_groups, budgets_of, env_budgets_of, with_added_defaults
from offirl_bench.errors import UserError
from offirl_bench.results import (
    data_mismatch,
    path_safe,
    read_records,
    save_figure_atomically,
    write_file_atomically,
)
from offirl_bench.tasks import env_family

TRUE_REWARD_MARK = "†"
BOOTSTRAP_REPS = 2000
EARLY_FALL_STEPS = 50
"""An evaluation episode that ends within this many steps has fallen early (issue 12's target: no seed's policy
does so on most episodes)."""


def group_runs(records: list[dict]) -> dict[str, dict[str, list[dict]]]:
    """Run records by row, then by task. A row is a label whose runs share one resolved config: runs under one
    label whose configs differ (say, made before and after a budget changed) become rows of their own, named
    ``label [config k]``, and are never averaged together."""
    by_label: dict[str, list[dict]] = defaultdict(list)
    for record in records:
        by_label[path_safe(record.get("label", record["agent"]))].append(record)
    rows: dict[str, dict[str, list[dict]]] = {}
    for label, runs in sorted(by_label.items()):
        groups = config_groups(runs)
        for k, group in enumerate(groups, start=1):
            name = label if len(groups) == 1 else f"{label} [config {k}]"
            rows[name] = defaultdict(list)
            for record in group:
                rows[name][record["task"]].append(record)
            rows[name] = dict(rows[name])
    return rows


def config_groups(runs: list[dict]) -> list[list[dict]]:
    """Runs split by resolved config, compared field by dotted field, in order of first appearance; a run joins a
    group whose every run has its config. Bookkeeping fields aside. A field a record lacks takes the default it
    was added with where the agent's config declares one (``ADDED_DEFAULTS``: the code before the field); any
    other field only the newer record has is not compared, but when each record has fields the other lacks (a
    field renamed, moved into a nested config or removed), the configs differ. Fields that the budget sets per
    environment family (``ENV_BUDGETS``) are compared only between runs on the same family."""
    views = [_comparable(record) for record in runs]  # resolved once per record, compared pairwise
    groups: list[list[int]] = []
    for i, view in enumerate(views):
        for group in groups:
            if all(_same_config(views[j], view) for j in group):
                group.append(i)
                break
        else:
            groups.append([i])
    return [[runs[i] for i in group] for group in groups]


def _same_config(a: tuple[dict, set[str], str], b: tuple[dict, set[str], str]) -> bool:
    (a_leaves, a_env_fields, a_env), (b_leaves, b_env_fields, b_env) = a, b
    if not (a_leaves.keys() <= b_leaves.keys() or b_leaves.keys() <= a_leaves.keys()):
        return False
    skipped = set() if a_env == b_env else a_env_fields | b_env_fields
    return all(a_leaves[k] == b_leaves[k] for k in (a_leaves.keys() & b_leaves.keys()) - skipped)


def _comparable(record: dict) -> tuple[dict, set[str], str]:
    """The record's config leaves, with the fields added since it was made at their old defaults; the fields its
    budget sets per environment family (none where the agent no longer resolves); and its environment family."""
    env = env_family(record["env_id"])
    try:
        config_cls = config_class(resolve_agent(record.get("agent_spec", record["agent"])))
    except UserError:
        return _leaves(record["config"]), set(), env
    per_env = env_budgets_of(config_cls).get(record["budget"], {})
    env_fields = {key for values in per_env.values() for key in values}
    return _leaves(with_added_defaults(record["config"], config_cls)), env_fields, env


def _leaves(config: dict, prefix: str = "") -> dict:
    """A record's config as ``{dotted name: value}``, bookkeeping fields left out."""
    leaves = {}
    for key, value in config.items():
        if isinstance(value, dict):
            leaves.update(_leaves(value, f"{prefix}{key}."))
        elif prefix or key not in BOOKKEEPING_FIELDS:
            leaves[prefix + key] = value
    return leaves


def score_matrix(runs_by_task: dict[str, list[dict]], tasks: list[str]) -> np.ndarray | None:
    """Normalised scores as ``(runs, tasks)`` (rliable's layout), truncated to the fewest seeds; ``None`` if a task
    is missing."""
    if any(t not in runs_by_task for t in tasks):
        return None
    per_task = [sorted(runs_by_task[t], key=lambda r: r["seed"]) for t in tasks]
    runs = min(len(p) for p in per_task)
    return np.array([[p[i]["final"]["normalized_score"] for p in per_task] for i in range(runs)])


@contextmanager
def _seeded_global_numpy(seed: int):
    """NumPy's global generator seeded for the duration, then restored.

    rliable's ``StratifiedBootstrap`` draws its resamples from ``np.random.choice`` and ignores the ``random_state``
    it is given, so this is the only way to make its intervals reproducible.
    """
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def bootstrap_per_row(matrices: dict[str, np.ndarray], func, seed: int = 0) -> tuple[dict, dict]:
    """rliable's point estimates and 95% stratified-bootstrap intervals of ``func``, per row label.

    Every row is resampled from the same seed, so that a row's interval depends on its own scores alone and not
    on which other rows the leaderboard has.
    """
    from rliable import library as rly

    points, intervals = {}, {}
    for label, matrix in matrices.items():
        with _seeded_global_numpy(seed):
            point, interval = rly.get_interval_estimates({label: matrix}, func, reps=BOOTSTRAP_REPS)
        points.update(point)
        intervals.update(interval)
    return points, intervals


def aggregate(matrices: dict[str, np.ndarray], seed: int = 0) -> dict[str, dict]:
    """IQM and mean with 95% stratified-bootstrap intervals, per row label."""
    from rliable import metrics

    def iqm_and_mean(scores):
        return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_mean(scores)])

    points, intervals = bootstrap_per_row(matrices, iqm_and_mean, seed)
    return {
        label: {
            "iqm": float(points[label][0]),
            "iqm_ci": intervals[label][:, 0].tolist(),
            "mean": float(points[label][1]),
            "mean_ci": intervals[label][:, 1].tolist(),
            "runs": int(matrices[label].shape[0]),
            "tasks": int(matrices[label].shape[1]),
        }
        for label in matrices
    }


def row_name(label: str, runs_by_task: dict[str, list[dict]]) -> str:
    """The row's label, marked when its agent used the true reward."""
    uses_reward = any(r["uses_true_reward"] is True for runs in runs_by_task.values() for r in runs)
    return f"{label} {TRUE_REWARD_MARK}" if uses_reward else label


def mean_and_spread(values: list[float], with_count: bool = True) -> str:
    """``mean ± std`` of seeds' scores, and ``(n=k)`` if asked; a single seed has no spread, so it shows none."""
    text = f"{np.mean(values):.1f}" if len(values) == 1 else f"{np.mean(values):.1f} ± {np.std(values):.1f}"
    return f"{text} (n={len(values)})" if with_count else text


def task_table(rows: dict, tasks: list[str]) -> list[str]:
    """Markdown: one line per row label, one column per task (mean ± std, seeds)."""
    lines = ["| agent | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for label, runs_by_task in rows.items():
        cells = []
        for task in tasks:
            scores = [r["final"]["normalized_score"] for r in runs_by_task.get(task, [])]
            cells.append(mean_and_spread(scores) if scores else "–")
        lines.append(f"| {row_name(label, runs_by_task)} | " + " | ".join(cells) + " |")
    return lines


def quality_table(rows: dict, tasks: list[str]) -> list[str]:
    """Markdown: the learned cost's quality (Pearson, Spearman, AUC; means over seeds) for agents that expose one."""
    lines = ["| agent | task | Pearson | Spearman | AUC | seeds |", "|---|---|---|---|---|---|"]
    for label, runs_by_task in rows.items():
        for task in tasks:
            runs = [r for r in runs_by_task.get(task, []) if r.get("reward_quality")]
            if runs:
                cells = [
                    _mean_or_dash([r["reward_quality"].get(k) for r in runs]) for k in ("pearson", "spearman", "auc")
                ]
                lines.append(f"| {label} | {task} | " + " | ".join(cells) + f" | {len(runs)} |")
    return lines if len(lines) > 2 else []


def early_falls_table(rows: dict, tasks: list[str]) -> list[str]:
    """Markdown: per row and task, the share of final evaluation episodes that end within
    :data:`EARLY_FALL_STEPS` steps (mean over seeds), and how many seeds end that way on most of them."""
    falls = {
        (label, task): [_early_share(r["final"]) for r in runs_by_task.get(task, []) if r["final"].get("lengths")]
        for label, runs_by_task in rows.items()
        for task in tasks
    }
    shown = [t for t in tasks if any(shares for (_, task), shares in falls.items() if task == t)]
    if not shown:
        return []
    lines = ["| agent | " + " | ".join(shown) + " |", "|---|" + "---|" * len(shown)]
    for label, runs_by_task in rows.items():
        cells = []
        for task in shown:
            shares = falls[label, task]
            most = sum(share > 0.5 for share in shares)
            seeds = f"{most} of {len(shares)} seed{'s' if len(shares) > 1 else ''}"
            cells.append(f"{np.mean(shares):.2f} ({seeds})" if shares else "–")
        lines.append(f"| {row_name(label, runs_by_task)} | " + " | ".join(cells) + " |")
    return lines


def _early_share(final: dict) -> float:
    return float(np.mean(np.asarray(final["lengths"]) < EARLY_FALL_STEPS))


def _mean_or_dash(values: list) -> str:
    values = [v for v in values if v is not None]
    return f"{np.mean(values):.3f}" if values else "–"


def aggregate_table(stats: dict[str, dict], rows: dict) -> list[str]:
    """Markdown: IQM and mean with their intervals."""
    lines = ["| agent | IQM [95% CI] | mean [95% CI] | tasks | runs per task |", "|---|---|---|---|---|"]
    for label, s in stats.items():
        iqm, mean = _with_interval(s["iqm"], s["iqm_ci"], s["runs"]), _with_interval(s["mean"], s["mean_ci"], s["runs"])
        lines.append(f"| {row_name(label, rows[label])} | {iqm} | {mean} | {s['tasks']} | {s['runs']} |")
    return lines


def _with_interval(value: float, interval: tuple, runs: int) -> str:
    """``value [low, high]``; one run per task leaves the bootstrap nothing to resample, so no interval."""
    return f"{value:.1f} [{interval[0]:.1f}, {interval[1]:.1f}]" if runs > 1 else f"{value:.1f} [one run]"


def tasks_by_env(records: list[dict]) -> dict[str, list[str]]:
    """The tasks that have runs, grouped by environment name (``hopper`` for ``Hopper-v5``)."""
    envs: dict[str, set] = defaultdict(set)
    for record in records:
        envs[env_family(record["env_id"]).lower()].add(record["task"])
    return {env: sorted(tasks) for env, tasks in sorted(envs.items())}


def comparable_matrices(rows: dict, tasks: list[str]) -> dict[str, np.ndarray]:
    """Score matrices of the rows that ran every one of ``tasks``."""
    matrices = {label: score_matrix(runs, tasks) for label, runs in rows.items()}
    return {label: m for label, m in matrices.items() if m is not None and len(m) > 0}


def build_leaderboard(results_dir: Path, out_dir: Path) -> Path:
    """Write ``LEADERBOARD.md`` and the figures under ``out_dir``; returns the Markdown file's path."""
    skipped: list = []
    everything = read_records(results_dir, skipped)
    records = [r for r in everything if not data_mismatch(r)]
    skipped += [
        (
            r["task"] + "/" + r.get("label", r["agent"]) + f"/seed-{r['seed']}",
            "its data did not match the manifest (a reduced copy or another build): not ranked",
        )
        for r in everything
        if data_mismatch(r)
    ]
    if not records:
        raise UserError(f"no run records under {results_dir}" + (f" ({len(skipped)} files skipped)" if skipped else ""))
    rows = group_runs(records)
    envs = tasks_by_env(records)
    figures = Path(out_dir) / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    lines = _header(records)
    for env, tasks in envs.items():
        lines += [f"## {env}", "", *task_table(rows, tasks), ""]
        matrices = comparable_matrices(rows, tasks)
        if matrices:
            lines += [
                f"Aggregate over the {len(tasks)} {env} tasks (rows that ran all of them):",
                "",
                *aggregate_table(aggregate(matrices), rows),
                "",
            ]
        plot_box(_displayed(env_scores(rows, tasks), rows), env, figures / f"box-{env}.png")
        lines += [f"![{env} scores](figures/box-{env}.png)", ""]
    lines += _overall_section(rows, envs, figures)
    quality = quality_table(rows, sorted({r["task"] for r in records}))
    if quality:
        lines += [
            "## Learned reward quality",
            "",
            "Correlation of `-cost` with the true reward and AUC of expert-vs-exploratory separation, "
            "on held-out transitions (computed by the suite; agents never see these rewards).",
            "",
            *quality,
            "",
        ]
    falls = early_falls_table(rows, sorted({r["task"] for r in records}))
    if falls:
        lines += [
            "## Early falls",
            "",
            f"The share of each row's final evaluation episodes that end within {EARLY_FALL_STEPS} steps (mean over "
            "seeds), and the seeds whose policy ends that way on most of them.",
            "",
            *falls,
            "",
        ]
    lines += _ablation_section(rows, figures)
    lines += _curves_section(rows, figures)
    lines += _skipped_section(skipped, results_dir)
    removed = remove_stale_figures(figures, lines)
    if removed:
        names = ", ".join(path.name for path in removed)
        print(f"offirl-bench: removed what the leaderboard no longer shows: {names}", file=sys.stderr)
    if skipped:
        print(
            f"offirl-bench: {len(skipped)} files under {results_dir} were not used; the Skipped section of "
            "LEADERBOARD.md says why",
            file=sys.stderr,
        )
    return write_file_atomically(Path(out_dir) / "LEADERBOARD.md", "\n".join(lines) + "\n")


OWN_FIGURES = ("box-*.png", "aggregate.png", "profiles.png", "ablation*.png", "curve-*.png")


def remove_stale_figures(figures: Path, lines: list[str]) -> list[Path]:
    """Delete the figures under ``figures`` with the leaderboard's own names (:data:`OWN_FIGURES`) that ``lines``
    no longer show (a task or row that left the results); returns them. Other files there are kept."""
    shown = "\n".join(lines)
    stale = sorted(
        {path for pattern in OWN_FIGURES for path in figures.glob(pattern) if f"(figures/{path.name})" not in shown}
    )
    for path in stale:
        path.unlink()
    return stale


def _skipped_section(skipped: list, results_dir: Path) -> list[str]:
    """The files the leaderboard did not use, and why."""
    if not skipped:
        return []
    lines = ["## Skipped", "", f"{len(skipped)} files under the results were not used:", ""]
    for path, why in skipped:
        shown = Path(path).relative_to(results_dir) if Path(path).is_relative_to(results_dir) else path
        lines.append(f"- `{path_safe(str(shown))}`: {why}")
    return lines + [""]


def _header(records: list[dict]) -> list[str]:
    return [
        "# offirl-bench leaderboard",
        "",
        f"Generated by `offirl-bench leaderboard` from {len(records)} run records. Do not edit by hand.",
        "",
        "Scores are normalised: 0 is the random policy, 100 the expert (`100 * (R - ref_min) / (ref_max - ref_min)`),"
        " for the final policy of each run, evaluated under the task's fixed protocol. "
        f"Rows marked {TRUE_REWARD_MARK} use the true reward (an upper bound, not an IRL agent). "
        f"Budgets of the runs: {_budget_counts(records)} (a row named `agent@budget` ran that budget; "
        "unmarked rows ran `standard`; `offirl-bench agents --show AGENT` prints each budget's values).",
        "",
        *_standard_budgets(records),
    ]


def _standard_budgets(records: list[dict]) -> list[str]:
    """A line per agent of the records: the fields its ``standard`` budget sets, from the agent's own config."""
    lines = []
    for spec in sorted({record.get("agent_spec", record["agent"]) for record in records}):
        try:
            config_cls = config_class(resolve_agent(spec))
        except UserError:
            continue
        values = budgets_of(config_cls).get("standard", {})
        per_env = env_budgets_of(config_cls).get("standard", {})
        shown = _settings(values) or "its defaults"
        on_envs = "".join(f"; on {env} also {_settings(v)}" for env, v in sorted(per_env.items()))
        lines.append(f"- `standard` for {spec}: {shown}{on_envs}.")
    return ["What `standard` sets:", "", *lines, ""] if lines else []


def _settings(values: dict) -> str:
    return ", ".join(f"`{k}={v}`" for k, v in sorted(values.items()))


def _budget_counts(records: list[dict]) -> str:
    counts: dict[str, int] = defaultdict(int)
    for record in records:
        counts[record["budget"]] += 1
    return ", ".join(f"`{budget}` ({n} runs)" for budget, n in sorted(counts.items()))


def _overall_section(rows: dict, envs: dict[str, list[str]], figures: Path) -> list[str]:
    all_tasks = [t for tasks in envs.values() for t in tasks]
    matrices = comparable_matrices(rows, all_tasks)
    if not matrices:
        return []
    stats = aggregate(matrices)
    plot_aggregates(_displayed(stats, rows), figures / "aggregate.png")
    plot_profiles(_displayed(matrices, rows), figures / "profiles.png")
    return [
        "## Overall",
        "",
        f"Rows that ran all {len(all_tasks)} tasks.",
        "",
        *aggregate_table(stats, rows),
        "",
        "![aggregate](figures/aggregate.png)",
        "",
        "![performance profiles](figures/profiles.png)",
        "",
    ]


def ablations_of(runs_by_task: dict[str, list[dict]]) -> tuple[type, dict[str, tuple[str, ...]]] | None:
    """The config class of a row's agent and its ablation groups (see ``config.ablation_groups``); ``None`` when
    the agent cannot be loaded here (a file that has moved, a plugin not installed)."""
    record = next(r for runs in runs_by_task.values() for r in runs)
    try:
        cls = config_class(resolve_agent(record.get("agent_spec", record["agent"])))
    except UserError:
        return None
    return cls, ablation_groups(cls)


def _ablation_section(rows: dict, figures: Path) -> list[str]:
    lines: list[str] = []
    for index, (title, fields, defaults, shown) in enumerate(ablation_rows(rows)):
        name = "ablation.png" if index == 0 else f"ablation-{index}.png"
        plot_ablation(_displayed(shown, rows), figures / name)
        tasks = sorted({task for runs in shown.values() for task in runs})
        base = ", ".join(f"`{f}={defaults[f]:.3g}`" for f in fields)
        lines += [
            f"## Ablation of {title}",
            "",
            f"Each variant changes one of {', '.join(f'`{f}`' for f in fields)}; the base row uses {base}.",
            "",
            *task_table(shown, tasks),
            "",
            f"![ablation]({'figures/' + name})",
            "",
        ]
    return lines


def ablation_rows(rows: dict) -> list[tuple[str, tuple[str, ...], dict, dict]]:
    """Per ablation group that has variants: its title, fields, default values and the rows to show (each base row
    and its variants, on the variants' tasks)."""
    found = []
    for base, runs_by_task in rows.items():
        known = ablations_of(runs_by_task) if "+" not in base else None
        for title, fields in (known[1] if known else {}).items():
            variants = {
                label: runs
                for label, runs in rows.items()
                if label.startswith(base + "+") and any(f"+{field}=" in label for field in fields)
            }
            if not variants:
                continue
            tasks = sorted({task for runs in variants.values() for task in runs})
            shown = {label: {t: r[t] for t in tasks if t in r} for label, r in {base: runs_by_task, **variants}.items()}
            defaults = {f.name: f.default for f in dataclasses.fields(known[0])}
            found.append((title, fields, defaults, shown))
    return found


def _displayed(by_label: dict, rows: dict) -> dict:
    """The same values keyed by each row's displayed name (with the true-reward mark), for figures."""
    return {row_name(label, rows[label]): value for label, value in by_label.items()}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def env_scores(rows: dict, tasks: list[str]) -> dict[str, np.ndarray]:
    """Every normalised score of each row on the given tasks (rows with none are left out)."""
    scores = {
        label: np.array([r["final"]["normalized_score"] for t in tasks for r in runs.get(t, [])])
        for label, runs in rows.items()
    }
    return {label: s for label, s in scores.items() if len(s)}


def wrapped_label(label: str, width: int = 40) -> str:
    """A row label broken into lines of at most about ``width`` characters at its ``+`` joins, so that a row named
    by the many fields it changes stays inside its figure."""
    lines, line = [], ""
    for k, part in enumerate(label.split("+")):
        piece = part if k == 0 else "+" + part
        if line and len(line) + len(piece) > width:
            lines.append(line)
            line = piece
        else:
            line += piece
    return "\n".join([*lines, line])


def plot_box(scores: dict[str, np.ndarray], env: str, path: Path) -> None:
    """The paper's box plot: normalised scores of every run of every task of an environment, one box per row."""
    plt = _pyplot()
    labels = [wrapped_label(label, 20) for label in scores]
    longest = max(len(line) for label in labels for line in label.splitlines())
    fig, ax = plt.subplots(figsize=(max(1.2, 0.065 * longest) * len(labels) + 2, 3.5))  # 7-point text: ~0.06 in
    ax.boxplot(list(scores.values()), tick_labels=labels)
    ax.set(ylabel="normalised score", title=env)
    ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)


def plot_aggregates(stats: dict[str, dict], path: Path) -> None:
    """IQM and mean per row with their 95% intervals."""
    plt = _pyplot()
    labels = list(stats)
    fig, axes = plt.subplots(1, 2, figsize=(8, 0.5 * len(labels) + 1.5), sharey=True)
    for ax, key in zip(axes, ("iqm", "mean")):
        for y, label in enumerate(labels):
            low, high = stats[label][f"{key}_ci"]
            ax.plot([low, high], [y, y], lw=6, alpha=0.5, color="tab:blue")
            ax.plot([stats[label][key]], [y], "k|", markersize=14)
        ax.set(title=key.upper() if key == "iqm" else "Mean", xlabel="normalised score")
    axes[0].set_yticks(range(len(labels)), [wrapped_label(label) for label in labels], fontsize=7)
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)


def plot_profiles(matrices: dict[str, np.ndarray], path: Path, seed: int = 0) -> None:
    """Performance profiles (fraction of runs above each score) with bootstrap bands, by rliable."""
    from rliable import library as rly
    from rliable import plot_utils

    plt = _pyplot()
    top = max(100.0, max(float(m.max()) for m in matrices.values()))
    taus = np.linspace(min(0.0, min(float(m.min()) for m in matrices.values())), top, 101)
    profiles, bands = bootstrap_per_row(matrices, lambda scores: rly.score_distributions(scores, taus), seed)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=bands,
        ax=ax,
        xlabel="normalised score (τ)",
        ylabel="fraction of runs > τ",
    )
    # one line per row, each followed by its band: label the lines, not the first artists drawn
    ax.legend(ax.get_lines()[: len(matrices)], [wrapped_label(label) for label in matrices], fontsize=7)
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)


def plot_ablation(rows: dict, path: Path) -> None:
    """Mean normalised score (± std over seeds) of each variant, per task, with each seed's score as a dot."""
    plt = _pyplot()
    tasks = sorted({t for runs in rows.values() for t in runs})
    labels = list(rows)
    width = 0.8 / len(labels)
    fig, ax = plt.subplots(figsize=(1.8 * len(tasks) + 2, 3.5))
    for k, label in enumerate(labels):
        legend_label = label
        for t, task in enumerate(tasks):
            scores = [r["final"]["normalized_score"] for r in rows[label].get(task, [])]
            if scores:
                ax.bar(
                    t + k * width,
                    np.mean(scores),
                    width,
                    yerr=np.std(scores),
                    color=f"C{k}",
                    alpha=0.7,
                    label=legend_label and wrapped_label(legend_label),
                )
                legend_label = None
                ax.plot([t + k * width] * len(scores), scores, "k.", markersize=6)
    ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks)
    ax.set(ylabel="normalised score")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)


def _curves_section(rows: dict, figures: Path) -> list[str]:
    """Learning curves per task, and the best-of-run table (the optimistic oracle protocol), for runs with curves."""
    with_curves = {
        label: {t: [r for r in runs if r.get("curve")] for t, runs in tasks.items()} for label, tasks in rows.items()
    }
    tasks = sorted({t for by_task in with_curves.values() for t, runs in by_task.items() if runs})
    if not tasks:
        return []
    lines = [
        "## Learning curves",
        "",
        "The suite evaluates each run's current policy every `eval_every` learner updates under the task's "
        "protocol; lines are the mean over seeds with a 95% t-interval (the axis follows the means and shows at "
        "least 0 to 100, so a wide band over few seeds runs off it).",
        "",
    ]
    for task in tasks:
        curves = {label: by_task[task] for label, by_task in with_curves.items() if by_task.get(task)}
        path = figures / f"curve-{task}.png"
        plot_curves(_displayed(curves, rows), task, path)
        lines += [f"![{task} learning curves](figures/{path.name})", ""]
    lines += [
        "### Best policy of each run (optimistic: oracle selection)",
        "",
        "The best curve point of each run, picked by looking at the real environment: the paper's "
        '"best policy" protocol. It overstates what an offline method can deliver; the tables above score '
        "the final policy.",
        "",
        "| agent | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for label, by_task in with_curves.items():
        cells = []
        for task in tasks:
            best = [r["best"]["normalized_score"] for r in by_task.get(task, []) if r.get("best")]
            cells.append(mean_and_spread(best) if best else "–")
        if any(cell != "–" for cell in cells):
            lines.append(f"| {row_name(label, rows[label])} | " + " | ".join(cells) + " |")
    return lines + [""] + _stability_section(with_curves, tasks) + _offline_selection_section(with_curves, tasks)


LATE_POINTS = 5


def _titled_table(title: str, intro: str, table: list[str]) -> list[str]:
    """A third-level section (title, one paragraph, the table), or nothing when there is no table."""
    return [f"### {title}", "", intro, "", *table, ""] if table else []


def _stability_section(with_curves: dict, tasks: list[str]) -> list[str]:
    return _titled_table(
        "How settled the curves are",
        f"Per row and task, the mean over seeds of: the mean score of each run's last {LATE_POINTS} curve points "
        "(a less noisy late estimate than the final policy alone), and the mean absolute change of the score "
        "between neighbouring points over the run's second half (how far the policy swings between two "
        "evaluations; a settled curve is near 0).",
        curve_stability_table(with_curves, tasks),
    )


def curve_stability_table(with_curves: dict, tasks: list[str]) -> list[str]:
    """Markdown: per row and task, the mean ± std over seeds of each run's mean score over its last
    :data:`LATE_POINTS` curve points, and the mean over seeds of its mean absolute score change between
    neighbouring points in the run's second half; only runs with at least 4 points."""
    lines = [f"| agent | task | last {LATE_POINTS} points | swing | seeds |", "|---|---|---|---|---|"]
    for label, by_task in with_curves.items():
        for task in tasks:
            scores = [[p["normalized_score"] for p in r["curve"]] for r in by_task.get(task, [])]
            scores = [s for s in scores if len(s) >= 4]
            if not scores:
                continue
            late = [np.mean(s[-LATE_POINTS:]) for s in scores]
            swing = [np.mean(np.abs(np.diff(s[len(s) // 2 :]))) for s in scores]
            cells = [mean_and_spread(late, with_count=False), f"{np.mean(swing):.1f}", str(len(scores))]
            lines.append(f"| {row_name(label, by_task)} | {task} | " + " | ".join(cells) + " |")
    return lines if len(lines) > 2 else []


def _offline_selection_section(with_curves: dict, tasks: list[str]) -> list[str]:
    return _titled_table(
        "Policy chosen offline (by the run's own model)",
        "The curve point whose policy has the highest `model_value` (its discounted return under the agent's own "
        "reward in the run's learned model, from the data's episode starts; no simulator), and how each offline "
        "signal ranks a run's points against their score (Spearman over the points, mean over seeds; `mean_cost` "
        "is the learned cost on the simulator's visited states, for comparison). Only runs whose curves carry "
        "the estimates.",
        offline_selection_table(with_curves, tasks),
    )


def offline_selection_table(with_curves: dict, tasks: list[str]) -> list[str]:
    """Markdown: per row and task, the score of the point with the highest ``model_value`` (mean ± std over seeds)
    and the mean Spearman of ``model_value``, ``-model_cost`` and ``-mean_cost`` with the score over each run's
    points."""
    header = "| agent | task | offline pick | model_value | -model_cost | -mean_cost | seeds |"
    lines = [header, "|---|---|---|---|---|---|---|"]
    for label, by_task in with_curves.items():
        for task in tasks:
            curves = [r["curve"] for r in by_task.get(task, []) if all("model_value" in p for p in r["curve"])]
            if not curves:
                continue
            picks = [max(curve, key=lambda p: p["model_value"])["normalized_score"] for curve in curves]
            ranks = [
                _mean_or_dash([score_rank_correlation(curve, key, sign) for curve in curves])
                for key, sign in (("model_value", 1), ("model_cost", -1), ("mean_cost", -1))
            ]
            cells = [mean_and_spread(picks, with_count=False), *ranks, str(len(curves))]
            lines.append(f"| {row_name(label, by_task)} | {task} | " + " | ".join(cells) + " |")
    return lines if len(lines) > 2 else []


def score_rank_correlation(curve: list[dict], key: str, sign: int = 1) -> float | None:
    """Spearman's rank correlation of ``sign * point[key]`` with the points' normalised score; ``None`` where the
    points lack ``key``, are fewer than 3, or either side is constant."""
    from scipy import stats

    points = [p for p in curve if key in p]
    if len(points) < 3 or len(points) < len(curve):
        return None
    signal = [sign * p[key] for p in points]
    score = [p["normalized_score"] for p in points]
    if len(set(signal)) < 2 or len(set(score)) < 2:
        return None
    return float(stats.spearmanr(signal, score).statistic)


def curve_band(runs: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Updates, mean score and the 95% t-interval over the runs, at the update counts every run has."""
    from scipy import stats

    points = [{p["updates"]: p["normalized_score"] for p in r["curve"]} for r in runs]
    updates = np.array(sorted(set.intersection(*(set(p) for p in points))))
    scores = np.array([[p[u] for u in updates] for p in points])
    mean = scores.mean(0)
    if len(runs) < 2:
        return updates, mean, mean, mean
    half = stats.t.ppf(0.975, len(runs) - 1) * scores.std(0, ddof=1) / np.sqrt(len(runs))
    return updates, mean, mean - half, mean + half


def plot_curves(curves: dict[str, list[dict]], task: str, path: Path) -> None:
    """Normalised score against learner updates, one line (mean) and band (95% interval) per row."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    means = []
    for k, (label, runs) in enumerate(curves.items()):
        updates, mean, low, high = curve_band(runs)
        ax.plot(updates, mean, color=f"C{k}", label=wrapped_label(f"{label} (n={len(runs)})"))
        ax.fill_between(updates, low, high, color=f"C{k}", alpha=0.2)
        means.append(mean)
    # the means set the axis (at least 0 to 100): a t-band over two seeds can be ten times wider than the scores
    every = np.concatenate(means)
    ax.set_ylim(min(-5.0, every.min() - 5), max(105.0, every.max() + 5))
    ax.set(xlabel="learner updates", ylabel="normalised score", title=task)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure_atomically(fig, path)
    plt.close(fig)
