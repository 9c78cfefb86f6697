"""Where the offline lane-change event F1 is lost: every predicted event that no expert command matches, and
every expert command that no prediction matches, sorted by what the expert saw at that moment.

    python -m planner.diagnostics.event_misses --checkpoint RUN/best.pt --data DATA [--data DATA2 ...] \\
        [--bias 0] [--tolerances 1,2,5] [--near 5] [--out misses.json]

The model runs once over its validation split (planner.decision_sweep.validation_logits). Predicted events are
the onsets of runs of the step-0 argmax calling left or right (--bias added to both change logits first), as
the validation's event metrics count them (planner/event_metrics.py); expert events are the dataset's commands;
a hit is the same direction within +-1 s (hwysim/lane_change_events.py).

A false alarm (a predicted event without a partner) gets the first reason that holds at its step:
    timing     an expert command of the same direction lies within +-near s: the call came 1 to `near` s
               early or late (the offsets to the nearest such command are kept: timing_offsets_s)
    busy       the recorded Travel Assist is not in None (the expert commands only there)
    timer      the expert commanded less than min_time_between_changes (10 s) before: its own wait between
               changes blocks it (the planner's history frames reach 5 s back)
    slow       the ego is below the expert's min_speed (3 m/s)
    no lane    the lane does not exist (the dataset's left / right availability)
    unsafe     the expert's safety condition fails on the recorded object list (planner/gap_check.py, the
               decision layer's gap check)
    tactics    none of these: the expert's conditions but its speed gain could all hold, and it kept its lane
A miss (an expert command without a partner): `timing` (a prediction of its direction within +-near s),
`opposite` (a prediction of the other direction within +-1 s), or `none`.

The first five false-alarm reasons are states the expert's rules rule out whatever the traffic does; the
decision layer's cool-down, interval and gap check (planner/decision.py) act on the same states in closed loop.
`tactics` and the misses are where the model and the expert read the traffic differently.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from hwysim.lane_change_events import DIRECTIONS, TOLERANCE_S, matched, onsets
from hwysim.state import CMD_LEFT, TA_NONE
from planner.event_metrics import COMMANDS, DT_S

FALSE_ALARM_REASONS = ("timing", "busy", "timer", "slow", "no lane", "unsafe", "tactics")
MISS_REASONS = ("timing", "opposite", "none")


def episode_arrays(dataset, rows: np.ndarray, predicted: np.ndarray) -> list[dict]:
    """Per episode, in time order: rows (n,), steps (n,), predicted CMD_* (n,), expert CMD_* (n,)."""
    rows = np.asarray(rows, np.int64)
    episodes, steps = dataset.take("episode", rows), dataset.take("step", rows).astype(np.int64)
    order = np.lexsort((steps, episodes))
    rows, episodes, steps, predicted = rows[order], episodes[order], steps[order], np.asarray(predicted)[order]
    expert = dataset.take("command", rows).astype(np.int64)
    bounds = np.flatnonzero(np.diff(episodes)) + 1
    return [{"rows": rows[p], "steps": steps[p], "predicted": predicted[p], "expert": expert[p]}
            for p in np.split(np.arange(rows.size), bounds) if p.size]


def classify(episodes: list[dict], context, tolerance_s: float = TOLERANCE_S, near_s: float = 5.0,
             timer_s: float = 10.0) -> dict:
    """Counts {"false_alarms": {direction: {reason: n}}, "misses": {direction: {reason: n}}, "hits": {...},
    "predicted": {...}, "expert": {...}} of the module docstring's rules.

    context(rows (m,), command (m,)) -> dict of (m,) arrays at those dataset rows: "busy" (Travel Assist not
    in None), "slow", "no_lane", "unsafe" (bool each), for a change in direction `command`."""
    tol, near, timer = tolerance_s / DT_S, near_s / DT_S, timer_s / DT_S
    counts = {"false_alarms": {d: dict.fromkeys(FALSE_ALARM_REASONS, 0) for d in DIRECTIONS},
              "misses": {d: dict.fromkeys(MISS_REASONS, 0) for d in DIRECTIONS},
              **{key: dict.fromkeys(DIRECTIONS, 0) for key in ("hits", "predicted", "expert")},
              "timing_offsets_s": []}  # per `timing` false alarm: its step less the nearest expert command's [s]
    for ep in episodes:
        steps = ep["steps"]
        expert_any = steps[ep["expert"] != 0]  # every expert command (its timer restarts at each)
        called = {d: onsets(steps, ep["predicted"], c) for d, c in COMMANDS.items()}
        commanded = {d: steps[ep["expert"] == c] for d, c in COMMANDS.items()}
        for d, c in COMMANDS.items():
            other = "right" if d == "left" else "left"
            p, e = np.sort(called[d]), np.sort(commanded[d])
            p_hit, e_hit = matched(p, e, tol)
            counts["hits"][d] += int(p_hit.sum())
            counts["predicted"][d] += int(p.size)
            counts["expert"][d] += int(e.size)
            alarms = p[~p_hit]
            if alarms.size:
                at = ep["rows"][np.searchsorted(steps, alarms)]
                state = context(at, np.full(alarms.size, c))
                reasons = counts["false_alarms"][d]
                for k, t in enumerate(alarms):
                    before = expert_any[(expert_any < t) & (expert_any > t - timer)]
                    if np.any(np.abs(e - t) <= near):
                        reasons["timing"] += 1
                        nearest = e[np.argmin(np.abs(e - t))]
                        counts["timing_offsets_s"].append(float((t - nearest) * DT_S))
                    elif state["busy"][k]:
                        reasons["busy"] += 1
                    elif before.size:
                        reasons["timer"] += 1
                    elif state["slow"][k]:
                        reasons["slow"] += 1
                    elif state["no_lane"][k]:
                        reasons["no lane"] += 1
                    elif state["unsafe"][k]:
                        reasons["unsafe"] += 1
                    else:
                        reasons["tactics"] += 1
            for t in e[~e_hit]:
                if np.any(np.abs(p - t) <= near):
                    counts["misses"][d]["timing"] += 1
                elif np.any(np.abs(called[other] - t) <= tol):
                    counts["misses"][d]["opposite"] += 1
                else:
                    counts["misses"][d]["none"] += 1
    return counts


def dataset_context(dataset):
    """classify's context from the dataset's recorded columns (the expert's thresholds: ExpertParams)."""
    from expert.rule_based import ExpertParams
    from planner.event_metrics import EGO_LENGTH_M, recorded_observation
    from planner.gap_check import change_is_clear

    params = ExpertParams()

    def context(rows, command):
        rows = np.asarray(rows, np.int64)
        left = command == CMD_LEFT
        available = np.where(left, dataset.take("left_available", rows), dataset.take("right_available", rows))
        objects = recorded_observation(dataset, rows)
        return {"busy": dataset.take("ta_state", rows) != TA_NONE,
                "slow": dataset.take("ego_speed", rows) < params.min_speed,
                "no_lane": ~available.astype(bool),
                "unsafe": ~change_is_clear(command, objects, np.arange(rows.size), EGO_LENGTH_M, params)}
    return context


def summary(counts: dict) -> dict:
    """Shares of each reason among the false alarms and misses, both directions pooled."""
    alarms = {r: sum(counts["false_alarms"][d][r] for d in DIRECTIONS) for r in FALSE_ALARM_REASONS}
    misses = {r: sum(counts["misses"][d][r] for d in DIRECTIONS) for r in MISS_REASONS}
    n_alarms, n_misses = sum(alarms.values()), sum(misses.values())
    offsets = np.asarray(counts["timing_offsets_s"])
    quartiles = [float(q) for q in np.percentile(offsets, [25, 50, 75])] if offsets.size else None
    return {"false_alarms": alarms, "misses": misses,
            "false_alarm_share": {r: (v / n_alarms if n_alarms else None) for r, v in alarms.items()},
            "miss_share": {r: (v / n_misses if n_misses else None) for r, v in misses.items()},
            "timing_early_share": float(np.mean(offsets < 0.0)) if offsets.size else None,
            "timing_offset_quartiles_s": quartiles}


def main(argv=None) -> int:
    from hwysim.dataset.storage import DatasetError
    from hwysim.errors import ConfigError
    from planner.decision import LABEL_TO_COMMAND
    from planner.decision_sweep import _grid, validation_logits
    from planner.event_metrics import event_counts
    from hwysim.lane_change_events import event_scores

    p = argparse.ArgumentParser(prog="python -m planner.diagnostics.event_misses", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, action="append", help="the checkpoint's training data (repeatable)")
    p.add_argument("--bias", type=float, default=0.0, help="added to the left and right logits (default: 0)")
    p.add_argument("--tolerances", default="1,2,5", help="event F1 also at these +-windows, s (default: 1,2,5)")
    p.add_argument("--near", type=float, default=5.0, help="the `timing` window, s (default: 5)")
    p.add_argument("--out", default=None, help="also write the counts as JSON here")
    args = p.parse_args(argv)
    try:
        tolerances = _grid(args.tolerances)
        if any(t <= 0 for t in tolerances) or args.near <= TOLERANCE_S or not np.isfinite(args.bias):
            raise ConfigError(f"--tolerances must be > 0 s, --near > {TOLERANCE_S:g} s and --bias finite")
        dataset, rows, logits, _ = validation_logits(args.checkpoint, args.data)
    except (ConfigError, DatasetError) as error:
        print(f"event_misses: error: {error}", file=sys.stderr)
        return 2
    logits = logits.astype(np.float64)
    logits[:, 1:3] += args.bias
    predicted = LABEL_TO_COMMAND[logits.argmax(axis=1)]
    counts = classify(episode_arrays(dataset, rows, predicted), dataset_context(dataset), near_s=args.near)
    shares = summary(counts)
    episodes, steps = dataset.take("episode", rows), dataset.take("step", rows)
    expert = dataset.take("command", rows).astype(np.int64)
    f1 = {f"{t:g}": event_scores(event_counts(episodes, steps, predicted, expert, tolerance_s=t))["both_f1"]
          for t in tolerances}
    hits, predicted_n, expert_n = (sum(counts[k].values()) for k in ("hits", "predicted", "expert"))
    print(f"{args.checkpoint}, bias {args.bias:g}: {predicted_n} predicted events, {expert_n} expert commands, "
          f"{hits} hits; event F1 " + ", ".join(f"+-{t} s {v:.3f}" for t, v in f1.items() if v is not None))
    print("false alarms: " + ", ".join(f"{r} {n} ({shares['false_alarm_share'][r]:.0%})"
                                       for r, n in shares["false_alarms"].items() if n))
    print("misses: " + ", ".join(f"{r} {n} ({shares['miss_share'][r]:.0%})" for r, n in shares["misses"].items() if n))
    if shares["timing_offset_quartiles_s"] is not None:
        q = shares["timing_offset_quartiles_s"]
        print(f"timing false alarms: {shares['timing_early_share']:.0%} before the expert's command; offset "
              f"quartiles {q[0]:+.2f} / {q[1]:+.2f} / {q[2]:+.2f} s")
    if args.out:
        from hwysim.atomic import write_text_atomic

        write_text_atomic(args.out, json.dumps({"checkpoint": args.checkpoint, "data": args.data, "bias": args.bias,
                                                "near_s": args.near, "event_f1": f1, "counts": counts,
                                                **shares}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
