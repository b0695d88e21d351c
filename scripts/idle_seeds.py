"""Issue 13's yardstick over seeds: the idle-mmd targets' ratios averaged over several seeds of one setting.

For each setting folder given, the CSVs ``FOLDER/TASK.csv`` (seed 0) and ``FOLDER/seedN/TASK.csv`` (seed N) are
read for every task named. Per case (task, policy, discount) and seed, the three ratios of the targets come from
the last five curve points: G/start (the generator's mean MMD² over the first point), G/marginal and
E-resampled/marginal (over the data marginal's MMD² at the first point). They are averaged over the seeds; a case
is met on average when all three means are at most 0.5. Printed per setting: each case's means with the
per-seed range of its largest ratio, the count met on average, the count met at every seed, and the mean over
the cases of the largest averaged ratio (the tie-break of the rule in leaderboard/idle-mmd/README.md).

Run from the repository root: ``.venv/bin/python scripts/idle_seeds.py leaderboard/idle-mmd/FOLDER ...
--seeds 0 1 2 --tasks halfcheetah-mixed hopper-mixed``.
"""

import argparse
import csv
import statistics
from collections import defaultdict
from pathlib import Path

LAST = 5
TARGET = 0.5


def seed_csv(folder: Path, task: str, seed: int) -> Path:
    """The CSV of one seed of a setting: seed 0 at the folder's top, others in ``seedN/``."""
    return folder / f"{task}.csv" if seed == 0 else folder / f"seed{seed}" / f"{task}.csv"


def case_ratios(path: Path) -> dict[tuple[str, str], tuple[float, float, float]]:
    """Per (policy, discount): G/start, G/marginal and E-resampled/marginal from the last five points."""
    groups = defaultdict(list)
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            groups[(row["policy"], row["discount"])].append(row)
    ratios = {}
    for case, rows in groups.items():
        rows.sort(key=lambda r: int(r["updates"]))
        generated = statistics.fmean(float(r["mmd"]) for r in rows[-LAST:])
        resampled = statistics.fmean(float(r["resampled_mmd"]) for r in rows[-LAST:])
        start, marginal = float(rows[0]["mmd"]), float(rows[0]["marginal_mmd"])
        ratios[case] = (generated / start, generated / marginal, resampled / marginal)
    return ratios


def summarise(folder: Path, tasks: list[str], seeds: list[int]) -> None:
    """Print one setting's averaged ratios, case by case, and its counts."""
    print(f"{folder.name} (seeds {' '.join(map(str, seeds))})")
    met_on_average = met_everywhere = 0
    worst = []
    for task in tasks:
        per_seed = [case_ratios(seed_csv(folder, task, s)) for s in seeds]
        for case in sorted(per_seed[0]):
            runs = [ratios[case] for ratios in per_seed]
            means = [statistics.fmean(r[i] for r in runs) for i in range(3)]
            largest = [max(r) for r in runs]
            on_average = max(means) <= TARGET
            everywhere = max(largest) <= TARGET
            met_on_average += on_average
            met_everywhere += everywhere
            worst.append(max(means))
            print(
                f"  {task.split('-')[0]} {case[0]} g {case[1]}: "
                + " / ".join(f"{m:.2f}" for m in means)
                + f"  (largest per seed {min(largest):.2f}-{max(largest):.2f}){'  MET' if on_average else ''}"
            )
    cases = len(worst)
    print(f"  met on average {met_on_average} of {cases}; at every seed {met_everywhere}; ", end="")
    print(f"mean largest ratio {statistics.fmean(worst):.3f}")


def main() -> None:
    """Summarise every setting folder given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--tasks", nargs="+", default=["halfcheetah-mixed", "hopper-mixed"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    args = parser.parse_args()
    for folder in args.folders:
        summarise(folder, args.tasks, args.seeds)


if __name__ == "__main__":
    main()
