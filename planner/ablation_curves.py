"""The learning curves of an ablation with --budgets (planner/ablation.py): every run's snapshot after B
samples seen, evaluated on the Table 2 protocol, summarised per variant, budget and density.

Per seed, the mean over its episodes at the density of
    time_to_finish_s   time to finish [s] (episodes that finished)
    lane_changes       left + right lane changes per episode
    ta_failures        failed Travel Assist requests per episode
then per variant the mean over seeds with a 95 % percentile bootstrap interval over the seeds' means
(planner/bootstrap.py, the interval table.md gives time to finish). table.md prints one row per
variant and budget; results.json keeps every number under "learning_curve"; curves.png plots them against
samples seen (planner/ablation_plots.py).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planner.ablation import budgets_of, curve_eval_folder, runs_of
from planner.bootstrap import bootstrap_interval

CURVE_METRICS = (("time_to_finish_s", "Time to finish (s)", 1), ("lane_changes", "Lane changes (L+R) / episode", 1),
                 ("ta_failures", "TA failures / episode", 2))  # per episode


def _episode_value(episode: dict, metric: str):
    if metric == "lane_changes":
        left, right = episode.get("left_lane_changes"), episode.get("right_lane_changes")
        return None if left is None or right is None else float(left) + float(right)
    value = episode.get(metric)
    return None if value is None else float(value)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def curve_entry(variant: str, budget: int, density: float, episodes_by_seed: dict) -> dict:
    """One point of the curves: {variant, budget, density, seeds, episodes, <metric>: {mean, seed_means,
    ci95_over_seeds}} from {seed: [episode dicts of hwysim eval's results.json]}."""
    entry = {"variant": variant, "budget": int(budget), "density": float(density),
             "seeds": sorted(episodes_by_seed), "episodes": 0}
    for metric, _, _ in CURVE_METRICS:
        seed_means = []
        for seed in sorted(episodes_by_seed):
            rows = [r for r in episodes_by_seed[seed] if float(r["density"]) == float(density)]
            seed_means.append(_mean(_episode_value(r, metric) for r in rows))
        entry[metric] = {"mean": _mean(seed_means), "seed_means": seed_means,
                         "ci95_over_seeds": bootstrap_interval(seed_means)}
    entry["episodes"] = sum(1 for seed in episodes_by_seed for r in episodes_by_seed[seed]
                            if float(r["density"]) == float(density))
    return entry


def collect_curves(settings, out: Path) -> list[dict]:
    """Every (variant, budget, density) point of the ablation in `out`; empty without --budgets."""
    points = []
    for variant in settings.variants:
        seeds = [s for v, s in runs_of(settings) if v == variant]
        for budget in budgets_of(settings):
            by_seed = {s: json.loads((curve_eval_folder(out, variant, s, budget) / "results.json").read_text())
                       ["episodes"] for s in seeds}
            points += [curve_entry(variant, budget, d, by_seed) for d in settings.densities]
    return points


def _cell(stat: dict, digits: int) -> str:
    if stat is None or stat["mean"] is None:
        return "n/a"
    text = f"{stat['mean']:.{digits}f}"
    if stat.get("ci95_over_seeds"):
        low, high = stat["ci95_over_seeds"]
        text += f" [{low:.{digits}f}, {high:.{digits}f}]"
    return text


def budget_label(samples: int) -> str:
    """250000 -> 250k, 2000000 -> 2M, 1500000 -> 1.5M, 8 -> 8."""
    for size, unit in ((1_000_000, "M"), (1_000, "k")):
        if samples >= size:
            return f"{samples / size:g}{unit}"
    return str(samples)


def curve_table_md(points: list[dict], densities) -> str:
    """The learning-curve table: one row per variant and budget, every metric at every density."""
    if not points:
        return ""
    by_key = {(p["variant"], p["budget"], p["density"]): p for p in points}
    header = ["Variant", "Samples seen"] + [f"{label} @ {d:g}" for _, label, _ in CURVE_METRICS for d in densities]
    lines = ["Learning curves: every run's snapshot after the given samples seen, same protocol; per episode, "
             "mean over seeds [95 % bootstrap interval over seeds]; lane changes are left + right.", "",
             "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for variant in dict.fromkeys(p["variant"] for p in points):
        for budget in sorted({p["budget"] for p in points if p["variant"] == variant}):
            cells = [variant, f"{budget:,}"]
            for metric, _, digits in CURVE_METRICS:
                for d in densities:
                    point = by_key.get((variant, budget, float(d)))
                    cells.append(_cell(point.get(metric) if point else None, digits))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
