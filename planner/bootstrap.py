"""The percentile bootstrap interval of a mean over seeds, shared by the ablation's tables
(planner/ablation_report.py, planner/ablation_curves.py)."""
from __future__ import annotations

import numpy as np

BOOTSTRAP_RESAMPLES = 10_000


def bootstrap_interval(seed_means, level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0):
    """Percentile bootstrap interval of the mean over seeds; None with fewer than 2 seeds."""
    means = np.asarray([m for m in seed_means if m is not None], np.float64)
    if means.size < 2:
        return None
    picks = np.random.default_rng(seed).integers(0, means.size, size=(resamples, means.size))
    resampled = means[picks].mean(axis=1)
    tail = 100 * (1 - level) / 2
    return [float(np.percentile(resampled, tail)), float(np.percentile(resampled, 100 - tail))]
