"""Issue 13's yardstick over seeds: the idle-mmd targets' ratios averaged over several seeds of one setting.

For each setting folder given, the CSVs ``FOLDER/TASK.csv`` (seed 0) and ``FOLDER/seedN/TASK.csv`` (seed N) are
read for every task named. Per case (task, policy, discount) and seed, the three ratios of the targets come from
the last five curve points: G/start (the generator's mean MMD² over the first point), G/marginal and
E-resampled/marginal (over the data marginal's MMD² at the first point). They are averaged over the seeds; a case
is met on average when all three means are at most 0.5. Printed per setting: each case's means with the
per-seed range of its largest ratio, the count met on average, the count met at every seed, and the mean over
the cases of the largest averaged ratio (the tie-break of the rule in leaderboard/idle-mmd/README.md).
``--discounts 0.99`` keeps only the cases of those discounts. ``--table`` prints instead one Markdown table of the
means, a column per setting (``--names`` names them).

Run from the repository root: ``.venv/bin/python scripts/idle_seeds.py leaderboard/idle-mmd/FOLDER ...
--seeds 0 1 2 --tasks halfcheetah-mixed hopper-mixed``.
"""

import argparse
import os
import statistics
import sys
from collections import defaultdict
from pathlib import Path

from baselines.experiments.idle_mmd import read_rows

LAST = 5
TARGET = 0.5


def seed_csv(folder: Path, task: str, seed: int) -> Path:
    """The CSV of one seed of a setting: seed 0 at the folder's top, others in ``seedN/``."""
    return folder / f"{task}.csv" if seed == 0 else folder / f"seed{seed}" / f"{task}.csv"


def case_ratios(path: Path) -> dict[tuple[str, str], tuple[float, float, float]]:
    """Per (policy, discount): G/start, G/marginal and E-resampled/marginal from the last five points."""
    if not path.exists():
        sys.exit(f"idle_seeds: {path} is missing (run idle-mmd with that --seed and --out first)")
    groups = defaultdict(list)
    for row in read_rows(path):
        groups[(row["policy"], f"{row['discount']:g}")].append(row)
    ratios = {}
    for case, rows in groups.items():
        rows.sort(key=lambda r: r["updates"])
        generated = statistics.fmean(r["mmd"] for r in rows[-LAST:])
        resampled = statistics.fmean(r["resampled_mmd"] for r in rows[-LAST:])
        start, marginal = rows[0]["mmd"], rows[0]["marginal_mmd"]
        ratios[case] = (generated / start, generated / marginal, resampled / marginal)
    return ratios


def averaged(
    folder: Path, tasks: list[str], seeds: list[int], discounts: list[str] | None = None
) -> dict[tuple[str, str, str], tuple[list, list]]:
    """Per case (environment, policy, discount): the three ratios' means over the seeds, and each seed's largest;
    with ``discounts``, only the cases of those."""
    cases = {}
    for task in tasks:
        per_seed = [case_ratios(seed_csv(folder, task, s)) for s in seeds]
        for case in sorted(c for c in per_seed[0] if discounts is None or c[1] in discounts):
            runs = [ratios[case] for ratios in per_seed]
            means = [statistics.fmean(r[i] for r in runs) for i in range(3)]
            cases[(task.split("-")[0], *case)] = (means, [max(r) for r in runs])
    return cases


def summarise(folder: Path, tasks: list[str], seeds: list[int], discounts: list[str] | None = None) -> None:
    """Print one setting's averaged ratios, case by case, and its counts."""
    print(f"{folder.name} (seeds {' '.join(map(str, seeds))})")
    cases = averaged(folder, tasks, seeds, discounts)
    for (env, policy, discount), (means, largest) in cases.items():
        met = "  MET" if max(means) <= TARGET else ""
        spread = f"(largest per seed {min(largest):.2f}-{max(largest):.2f})"
        print(f"  {env} {policy} g {discount}: " + " / ".join(f"{m:.2f}" for m in means) + f"  {spread}{met}")
    on_average = sum(max(means) <= TARGET for means, _ in cases.values())
    everywhere = sum(max(largest) <= TARGET for _, largest in cases.values())
    worst = statistics.fmean(max(means) for means, _ in cases.values())
    print(f"  met on average {on_average} of {len(cases)}; at every seed {everywhere}; mean largest ratio {worst:.3f}")


def markdown_table(
    folders: list[Path],
    tasks: list[str],
    seeds: list[int],
    names: list[str] | None = None,
    discounts: list[str] | None = None,
) -> None:
    """Print one Markdown table: a row per case, a column per setting, the means in bold where the case is met.

    The columns take ``names``, by default each folder's name less the words all the folders' names share."""
    settings = [averaged(folder, tasks, seeds, discounts) for folder in folders]
    if names is None:
        shared = os.path.commonprefix([folder.name for folder in folders]) if len(folders) > 1 else ""
        names = [folder.name[shared.rfind("-") + 1 :] for folder in folders]  # whole words only
    print("| case | " + " | ".join(names) + " |")
    print("|---" * (len(folders) + 1) + "|")
    for case in settings[0]:
        cells = []
        for cases in settings:
            means, _ = cases[case]
            text = " / ".join(f"{m:.2f}" for m in means)
            cells.append(f"**{text}**" if max(means) <= TARGET else text)
        print(f"| {case[0]} {case[1]} g {case[2]} | " + " | ".join(cells) + " |")


def main() -> None:
    """Summarise every setting folder given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--tasks", nargs="+", default=["halfcheetah-mixed", "hopper-mixed"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--table", action="store_true", help="one Markdown table of every setting's means")
    parser.add_argument("--names", nargs="+", help="the table's column names, one per folder")
    parser.add_argument("--discounts", nargs="+", help="only the cases of these discounts (as the CSVs write them)")
    args = parser.parse_args()
    if args.names is not None and len(args.names) != len(args.folders):
        parser.error(f"--names takes one name per folder ({len(args.folders)}), got {len(args.names)}")
    if args.table:
        return markdown_table(args.folders, args.tasks, args.seeds, args.names, args.discounts)
    for folder in args.folders:
        summarise(folder, args.tasks, args.seeds, args.discounts)


if __name__ == "__main__":
    main()
