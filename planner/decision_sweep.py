"""Offline sweep of the decision layer on a checkpoint's validation split (never the eval track).

    python -m planner.decision_sweep --checkpoint RUN/best.pt --data DATA [--data DATA2 ...] \\
        [--bias 0,1,2] [--prior-tau 0] [--hold 1,2,3] [--threshold 0] [--cooldown 0,2] [--min-interval 0,10] \\
        [--gap-check 0,1] [--decision-period 0.1] [--out sweep.json]

The model runs once over the validation episodes of its own split (the checkpoint's --data, in the order
given to `hwysim train`; the split is checked against the checkpoint's), giving every sample's step-0 logits.
Then every combination of the grids (bias is added to both the left and the right logit) is replayed per
episode by planner.event_metrics.offline_requests, as ModelPolicy would run it on the expert's states, and
scored against the expert's commands (event precision / recall / F1, +-1 s). Printed one line per setting,
best event F1 first, with the requests per expert command (the rate the closed-loop target bounds); --out
writes them all as JSON. The closed loop then checks the chosen few on the training track
(`hwysim eval --track train`).
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys

import numpy as np
import torch

from hwysim.dataset.storage import DatasetError
from hwysim.errors import ConfigError


def _switches(text: str) -> list:
    values = _grid(text, int)
    if any(v not in (0, 1) for v in values):
        raise ConfigError(f"--gap-check {text!r}: 0, 1 or 0,1 allowed")
    return [bool(v) for v in values]


def _grid(text: str, kind=float) -> list:
    try:
        values = [kind(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ConfigError(f"not a comma-separated list of numbers: {text!r}") from None
    if not values:
        raise ConfigError(f"empty list: {text!r}")
    return values


@torch.inference_mode()
def validation_logits(checkpoint_path, data_paths, batch_size: int = 256):
    """(dataset, val rows (n,), step-0 logits (n, 4) float32, checkpoint dict) of a checkpoint's validation split."""
    from hwysim.track import load_track
    from planner.checkpoint import load_planner
    from planner.data import PlannerData, split_episodes
    from planner.inference import inference_network
    from planner.train import open_datasets

    model, normaliser, data = load_planner(checkpoint_path)
    dataset = open_datasets(data_paths)
    split = split_episodes(dataset, float(data["train_config"].get("val_fraction", 0.1)))
    if [int(e) for e in split.val_episodes] != [int(e) for e in data["split"]["val_episodes"]]:
        raise ConfigError(f"{checkpoint_path}: its validation episodes are not this --data's; pass the --data "
                          f"it was trained on, in the same order")
    samples = PlannerData(dataset, split.val_rows, normaliser, load_track(dataset.config.get("track", "train")),
                          speed_target=str(data["train_config"].get("speed_target", "set")))
    network = inference_network(model)
    logits = np.zeros((len(samples), 4), np.float32)
    for start in range(0, len(samples), batch_size):
        batch = samples[list(range(start, min(start + batch_size, len(samples))))]
        out = network(batch["objects"], batch["frame_mask"], batch["object_mask"], batch["images"])
        logits[start:start + batch["objects"].shape[0]] = out["lane_change"][:, 0, :].float().numpy()
    return dataset, split.val_rows, logits, data


def sweep(dataset, rows, logits, class_counts, grids: dict, decision_steps: int) -> list[dict]:
    """One result per combination of grids (bias, prior_tau, hold, threshold, cooldown_s, min_interval_s,
    gap_check), best F1 first."""
    from planner.decision import DecisionSettings
    from planner.event_metrics import offline_requests, request_event_metrics

    results = []
    for bias, tau, hold, threshold, cooldown, interval, gap in itertools.product(
            grids["bias"], grids["prior_tau"], grids["hold"], grids["threshold"], grids["cooldown_s"],
            grids["min_interval_s"], grids["gap_check"]):
        settings = DecisionSettings(bias_left=bias, bias_right=bias, prior_tau=tau, hold=hold, threshold=threshold,
                                    cooldown_s=cooldown, min_interval_s=interval, gap_check=gap)
        requests = offline_requests(dataset, rows, logits, settings, class_counts, decision_steps)
        metrics = request_event_metrics(dataset, rows, requests)
        expert = metrics["event_both_expert"]
        rate = metrics["event_both_predicted"] / expert if expert else None
        results.append({"decision": settings.to_dict(), "requests_per_expert_command": rate, **metrics})
    results.sort(key=lambda r: -1.0 if r["event_both_f1"] is None else r["event_both_f1"], reverse=True)
    return results


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m planner.decision_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, action="append", help="the checkpoint's training data (repeatable)")
    p.add_argument("--bias", default="0", help="comma-separated biases added to the left and right logits")
    p.add_argument("--prior-tau", default="0", help="comma-separated tau of the prior adjustment")
    p.add_argument("--hold", default="1", help="comma-separated K (consecutive decisions / window)")
    p.add_argument("--threshold", default="0", help="comma-separated windowed probability thresholds (0: argmax)")
    p.add_argument("--cooldown", default="0", help="comma-separated cool-downs, s")
    p.add_argument("--min-interval", default="0", help="comma-separated minimum intervals between requests, s")
    p.add_argument("--gap-check", default="0", help="0 (off), 1 (on) or 0,1: the gap check on the recorded object "
                                                    "lists")
    p.add_argument("--decision-period", type=float, default=0.1, help="s (default: 0.1)")
    p.add_argument("--out", default=None, help="write every result as JSON here")
    args = p.parse_args(argv)
    try:
        grids = {"bias": _grid(args.bias), "prior_tau": _grid(args.prior_tau), "hold": _grid(args.hold, int),
                 "threshold": _grid(args.threshold), "cooldown_s": _grid(args.cooldown),
                 "min_interval_s": _grid(args.min_interval), "gap_check": _switches(args.gap_check)}
        from planner.decision import DecisionSettings

        for values in itertools.product(*grids.values()):
            try:
                DecisionSettings(*[values[0], values[0], *values[1:]]).validate()
            except ValueError as error:
                raise ConfigError(str(error)) from None
        dataset, rows, logits, data = validation_logits(args.checkpoint, args.data)
        steps = max(1, int(round(args.decision_period / 0.02)))
        results = sweep(dataset, rows, logits, data.get("class_counts"), grids, steps)
    except (ConfigError, DatasetError) as error:
        print(f"decision_sweep: error: {error}", file=sys.stderr)
        return 2

    def shown(value, digits=3):
        return "-" if value is None else f"{value:.{digits}f}"

    for r in results:
        d = r["decision"]
        print(f"bias {d['bias_left']:g} tau {d['prior_tau']:g} hold {d['hold']} threshold {d['threshold']:g} "
              f"cooldown {d['cooldown_s']:g} s interval {d['min_interval_s']:g} s gap check "
              f"{'on' if d['gap_check'] else 'off'}: event F1 {shown(r['event_both_f1'])} (left "
              f"{shown(r['event_left_f1'])}, right {shown(r['event_right_f1'])}), requests per expert command "
              f"{shown(r['requests_per_expert_command'], 2)}")
    if args.out:
        from hwysim.atomic import write_text_atomic

        write_text_atomic(args.out, json.dumps({"checkpoint": args.checkpoint, "data": args.data,
                                                "validation_samples": int(rows.size), "results": results},
                                               indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
