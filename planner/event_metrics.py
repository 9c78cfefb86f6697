"""Offline lane-change event metrics of the planner on a set of dataset rows (the validation split).

A user sees signals, not per-step labels, so beside step-0 macro-F1 the validation reports events
(hwysim/lane_change_events.py has the matching rule: same direction, within +-1 s, each expert command
matched at most once):
    expert events     the dataset's `command` column: the steps where the expert sent left / right (one step
                      per command)
    predicted events  per episode in time order, the onsets of runs of the same change prediction (step-0
                      argmax, transition -> keep) on consecutive steps: a run of 13 "left" samples before the
                      expert's command is one call, as the Travel Assist would take it (a request is sent once)
Keys: event_<left|right|both>_<precision|recall|f1|hits|predicted|expert>.

The events need whole episodes in time order: with --limit-val-batches (a random subset of the validation
samples) or under DDP (each rank sees a share) the runs are cut into pieces, so the trainer reports them only
when one process validated every validation sample (None otherwise).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from hwysim.lane_change_events import DIRECTIONS, TOLERANCE_S, add_episode, empty_counts, event_scores, onsets
from hwysim.params import SimParams
from hwysim.state import CMD_LEFT, CMD_RIGHT
from planner.gap_check import change_is_clear

DT_S = 0.02  # [s] one dataset sample = one simulator step
EVENT_KEYS = tuple(f"event_{d}_{m}" for d in DIRECTIONS + ("both",)
                   for m in ("precision", "recall", "f1", "hits", "predicted", "expert"))
COMMANDS = {"left": int(CMD_LEFT), "right": int(CMD_RIGHT)}


def event_counts(episodes: np.ndarray, steps: np.ndarray, predicted: np.ndarray, expert: np.ndarray,
                 tolerance_s: float = TOLERANCE_S, runs: bool = True) -> dict:
    """Matched event counts (lane_change_events.empty_counts layout) of samples (n,) each: episode id, step
    in the episode, predicted CMD_* and expert CMD_*, in any order (sorted here by episode, then step).
    runs: a predicted event is the onset of a run of predictions; False: every predicted change (requests)."""
    order = np.lexsort((steps, episodes))
    episodes, steps = np.asarray(episodes)[order], np.asarray(steps, np.int64)[order]
    predicted, expert = np.asarray(predicted)[order], np.asarray(expert)[order]
    counts = empty_counts()
    bounds = np.flatnonzero(np.diff(episodes)) + 1
    for part in np.split(np.arange(episodes.size), bounds):
        if part.size == 0:
            continue
        s = steps[part]
        called = {d: onsets(s, predicted[part], c) if runs else s[predicted[part] == c] for d, c in COMMANDS.items()}
        add_episode(counts, called,
                    {d: s[expert[part] == c] for d, c in COMMANDS.items()}, tolerance_s / DT_S)
    return counts


def offline_event_metrics(dataset, rows: np.ndarray, predicted: np.ndarray) -> dict:
    """EVENT_KEYS of predicted CMD_* (n,) at dataset rows (n,) against the dataset's expert commands."""
    rows = np.asarray(rows, np.int64)
    counts = event_counts(dataset.take("episode", rows), dataset.take("step", rows), np.asarray(predicted),
                          dataset.take("command", rows).astype(np.int64))
    return {f"event_{key}": value for key, value in event_scores(counts).items()}


def offline_requests(dataset, rows: np.ndarray, logits: np.ndarray, settings, class_counts=None,
                     decision_steps: int = 5) -> np.ndarray:
    """(n,) CMD_* the decision layer (planner/decision.py) would request at dataset rows (n,) from their
    step-0 logits (n, 4), replayed per episode in time order as ModelPolicy runs it: a decision every
    decision_steps steps from the episode start, the cool-down fed the recorded Travel Assist states, keep
    between decisions, the gap check (when on) fed the recorded object lists. The states are the expert's (the
    layer does not change them offline)."""
    from planner.decision import DecisionLayer

    rows = np.asarray(rows, np.int64)
    episodes, steps = dataset.take("episode", rows), dataset.take("step", rows).astype(np.int64)
    ids, episode_index = np.unique(episodes, return_inverse=True)
    grid = np.full((ids.size, int(steps.max()) + 1), -1, np.int64)  # (episodes, steps) -> position in rows
    grid[episode_index, steps] = np.arange(rows.size)
    ta_state = dataset.take("ta_state", rows).astype(np.int64)
    left, right = dataset.take("left_available", rows), dataset.take("right_available", rows)
    layer = DecisionLayer(ids.size, settings, class_counts)
    objects = recorded_observation(dataset, rows) if layer.settings.gap_check else None
    requests = np.zeros(rows.size, np.int64)
    for step in range(grid.shape[1]):
        envs = np.flatnonzero(grid[:, step] >= 0)
        at = grid[envs, step]
        layer.observe(envs, ta_state[at], np.full(envs.size, step))
        if step % decision_steps == 0 and envs.size:
            clear = None if objects is None else (lambda command, at=at: change_is_clear(command, objects, at,
                                                                                        EGO_LENGTH_M))
            requests[at] = layer.decide(envs, logits[at], np.full(envs.size, step), left[at], right[at],
                                        is_clear=clear)
    return requests


EGO_LENGTH_M = SimParams().ego_length  # [m] the ego of every collected dataset


def recorded_observation(dataset, rows: np.ndarray) -> SimpleNamespace:
    """What planner.gap_check.change_is_clear reads, at dataset rows (n,): ego speed and lane (n,), the object
    list (n, 20); an object slot is valid where its lane ID is > 0 (hwysim/dataset/schema.py)."""
    take = lambda name: dataset.take(name, rows)  # noqa: E731
    lane_id = take("obj_lane_id").astype(np.int64)
    return SimpleNamespace(ego_speed=take("ego_speed").astype(np.float64), lane_id=take("lane_id").astype(np.int64),
                           obj_x=take("obj_x").astype(np.float64), obj_speed=take("obj_speed").astype(np.float64),
                           obj_lane_id=lane_id, obj_length=take("obj_length").astype(np.float64),
                           obj_valid=lane_id > 0)


def request_event_metrics(dataset, rows: np.ndarray, requests: np.ndarray) -> dict:
    """EVENT_KEYS of requests (n,) at rows (n,): every request made while the recorded Travel Assist was idle
    (None) is one predicted event, as the closed-loop agreement counts them (hwysim/agreement.py)."""
    from hwysim.state import CMD_KEEP, TA_NONE

    rows = np.asarray(rows, np.int64)
    idle = dataset.take("ta_state", rows) == TA_NONE
    counts = event_counts(dataset.take("episode", rows), dataset.take("step", rows),
                          np.where(idle, requests, CMD_KEEP), dataset.take("command", rows).astype(np.int64),
                          runs=False)
    return {f"event_{key}": value for key, value in event_scores(counts).items()}
