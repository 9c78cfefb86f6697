"""Lane-change events: a predicted command is a hit when the reference commanded the same direction close by.

    hits = match_events(predicted_times, expert_times, tolerance)     # one episode, one direction
    scores = event_scores(counts)                                      # precision, recall, F1

Within one episode and one direction, every predicted event (a time) is a hit when an expert event of the
same direction lies within +-tolerance of it, and each expert event matches at most one prediction. The
matching is greedy in time order (each prediction takes the earliest unmatched expert event in its window),
which for equal windows on a line gives the largest number of hits. Step-0 F1 punishes a call 0.3 s early;
these scores do not, and they say what a user sees: signals that the expert would also have given.

Used offline (planner/event_metrics.py: validation predictions against the dataset's expert commands) and in
closed loop (hwysim/agreement.py: a model's requests against the expert's decisions on the same states).
"""
from __future__ import annotations

import numpy as np

DIRECTIONS = ("left", "right")
TOLERANCE_S = 1.0  # [s] +-1 s


def match_events(predicted, expert, tolerance: float) -> int:
    """Hits among predicted event times (any order) against expert event times of the same episode and
    direction, each expert event used at most once (times and tolerance in one unit, e.g. steps)."""
    return int(matched(predicted, expert, tolerance)[0].sum())


def matched(predicted, expert, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The matching of match_events event by event: (predicted_hit, expert_hit) bool arrays in the order of
    np.sort(predicted) and np.sort(expert), True where the event has its partner."""
    predicted, expert = np.sort(np.asarray(predicted, np.float64)), np.sort(np.asarray(expert, np.float64))
    predicted_hit, expert_hit = np.zeros(predicted.size, bool), np.zeros(expert.size, bool)
    j = 0
    for k, t in enumerate(predicted):
        while j < expert.size and expert[j] < t - tolerance:
            j += 1  # too early for this prediction, so for every later one too
        if j < expert.size and expert[j] <= t + tolerance:
            predicted_hit[k] = expert_hit[j] = True
            j += 1
    return predicted_hit, expert_hit


def empty_counts() -> dict:
    """{direction: {"hits", "predicted", "expert"}} all zero."""
    return {d: {"hits": 0, "predicted": 0, "expert": 0} for d in DIRECTIONS}


def add_episode(counts: dict, predicted: dict, expert: dict, tolerance: float) -> None:
    """Add one episode's events, {direction: times} each, to counts (empty_counts())."""
    for d in DIRECTIONS:
        p, e = np.asarray(predicted.get(d, ())), np.asarray(expert.get(d, ()))
        counts[d]["hits"] += match_events(p, e, tolerance)
        counts[d]["predicted"] += int(p.size)
        counts[d]["expert"] += int(e.size)


def event_scores(counts: dict) -> dict:
    """{"<d>_precision", "<d>_recall", "<d>_f1", "<d>_hits", "<d>_predicted", "<d>_expert"} for d = left,
    right and both (their sums). Precision is None without predictions, recall None without expert events,
    F1 None when either is None (0 when both are 0)."""
    both = {key: sum(counts[d][key] for d in DIRECTIONS) for key in ("hits", "predicted", "expert")}
    out = {}
    for d, c in list(counts.items()) + [("both", both)]:
        precision = c["hits"] / c["predicted"] if c["predicted"] else None
        recall = c["hits"] / c["expert"] if c["expert"] else None
        if precision is None or recall is None:
            f1 = None
        else:
            f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
        out.update({f"{d}_precision": precision, f"{d}_recall": recall, f"{d}_f1": f1, f"{d}_hits": c["hits"],
                    f"{d}_predicted": c["predicted"], f"{d}_expert": c["expert"]})
    return out


def onsets(steps: np.ndarray, commands: np.ndarray, command: int) -> np.ndarray:
    """Steps where a run of `command` starts: commands[k] == command and the previous sample is not both the
    step before and the same command. steps (n,) ascending within one episode, commands (n,)."""
    steps, commands = np.asarray(steps, np.int64), np.asarray(commands)
    hit = commands == command
    continued = np.zeros_like(hit)
    continued[1:] = hit[:-1] & (np.diff(steps) == 1)
    return steps[hit & ~continued]
