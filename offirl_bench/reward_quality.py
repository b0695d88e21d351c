"""How good a learned cost is, measured by the suite against the true reward the agent never saw.

The sample is held out from training where the task allows: expert episodes
after the ones the task hands out, plus a random sample of exploratory
transitions. Reported: Pearson and Spearman correlations between ``-cost`` and
the true reward (``None`` for a constant cost), and the ROC AUC of ``-cost`` separating expert from
exploratory transitions.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import stats

from offirl_bench.data import load_minari_dataset, read_transitions
from offirl_bench.tasks import TaskSpec

SAMPLE_PER_PART = 5_000


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` ranking positives above negatives (ties count half)."""
    ranks = stats.rankdata(scores)
    n_pos, n_neg = positive.sum(), (~positive).sum()
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def quality_sample(task: TaskSpec, seed: int = 0) -> dict[str, np.ndarray]:
    """Held-out expert transitions and exploratory transitions with their true rewards."""
    rng = np.random.default_rng(seed)
    expert_set = load_minari_dataset(task.expert_dataset)
    held_out = (
        range(task.expert_episodes, expert_set.total_episodes)
        if expert_set.total_episodes > task.expert_episodes
        else range(expert_set.total_episodes)
    )
    expert = read_transitions(task.expert_dataset, held_out, with_rewards=True)
    exploratory = [read_transitions(i, with_rewards=True) for i in task.exploratory_datasets]
    parts = [(expert, True)] + [(part, False) for part in exploratory]
    picked = [
        (part, is_expert, rng.choice(len(part), min(len(part), SAMPLE_PER_PART), replace=False))
        for part, is_expert in parts
    ]
    return {
        "obs": np.concatenate([p.obs[i] for p, _, i in picked]),
        "action": np.concatenate([p.action[i] for p, _, i in picked]),
        "reward": np.concatenate([p.reward[i] for p, _, i in picked]),
        "is_expert": np.concatenate([np.full(len(i), e) for _, e, i in picked]),
    }


def reward_quality(cost: Callable[[np.ndarray, np.ndarray], np.ndarray], task: TaskSpec) -> dict:
    """Pearson, Spearman and expert-vs-exploratory AUC of ``-cost`` on the task's quality sample."""
    sample = quality_sample(task)
    learned = -np.asarray(cost(sample["obs"], sample["action"]), dtype=np.float64).reshape(-1)
    if np.std(learned) == 0:
        correlations = {"pearson": None, "spearman": None}
    else:
        correlations = {
            "pearson": float(stats.pearsonr(learned, sample["reward"])[0]),
            "spearman": float(stats.spearmanr(learned, sample["reward"])[0]),
        }
    return {**correlations, "auc": roc_auc(learned, sample["is_expert"]), "samples": int(len(learned))}
