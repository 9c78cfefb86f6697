"""Closed-loop check of decision-layer settings and checkpoints on a training track (never the eval track).

    python -m planner.diagnostics.closed_loop_sweep --checkpoint NAME=RUN/best.pt [--checkpoint ...] \\
        --setting argmax --setting hold=5,bias=-1 [--setting ...] [--track train] [--densities 5,15,25] \\
        [--episodes 6] [--seed 0] [--max-steps 20000] [--out sweep.json]

A setting is `argmax` (the paper's rule), `default` (DecisionSettings(), what `hwysim eval` uses unless told
otherwise) or comma-separated KEY=VALUE on top of the argmax (a part not named is off): bias (both change
logits), bias_left, bias_right, tau (prior_tau), hold, threshold, cooldown (cooldown_s), interval
(min_interval_s), gap (gap_check, 1 = on, 0 = off) and rpcap (right_pass_cap, 1 = on, 0 = off).
Every checkpoint drives with every setting on the same episodes as the expert (hwysim.eval_protocol, the
`hwysim eval` protocol), and one markdown table row per (checkpoint, setting) and density is printed: lane
changes, refused or failed Travel Assist requests, time to finish and keep-right violation share per episode,
and the closed-loop event F1 against the expert's calls in the same states. This is the step after
`python -m planner.decision_sweep` (offline, on the validation split): the shortlist checked where the
model's own calls change the states it sees.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

from hwysim.atomic import write_text_atomic
from hwysim.errors import ConfigError

KEYS = {"bias": ("bias_left", "bias_right"), "bias_left": ("bias_left",), "bias_right": ("bias_right",),
        "tau": ("prior_tau",), "hold": ("hold",), "threshold": ("threshold",), "cooldown": ("cooldown_s",),
        "interval": ("min_interval_s",), "gap": ("gap_check",), "rpcap": ("right_pass_cap",)}


def parse_setting(text: str):
    """'argmax', 'default' or 'hold=5,bias=-1' (on the argmax) -> planner.decision.DecisionSettings; ConfigError
    naming what is allowed."""
    from planner.decision import DecisionSettings

    if text.strip() == "default":
        return DecisionSettings()
    values: dict = {}
    if text.strip() != "argmax":
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = part.partition("=")
            if not sep or key not in KEYS:
                raise ConfigError(f"--setting {text!r}: {part!r} is not KEY=VALUE with KEY one of "
                                  f"{', '.join(KEYS)} (or the whole setting 'argmax' or 'default')")
            try:
                flag = key in ("gap", "rpcap")  # 1 = on, 0 = off
                number = int(value) if key == "hold" or flag else float(value)
                if flag and number not in (0, 1):
                    raise ValueError
                number = bool(number) if flag else number
            except ValueError:
                raise ConfigError(f"--setting {text!r}: {key} must be a number{' (0 or 1)' if flag else ''}, "
                                  f"got {value!r}") from None
            for field in KEYS[key]:
                values[field] = number
    settings = replace(DecisionSettings.argmax(), **values)  # the parts named, on the plain argmax
    try:
        settings.validate()
    except ValueError as error:
        raise ConfigError(f"--setting {text!r}: {error}") from None
    return settings


def _mean(row: dict, key: str) -> float | None:
    """The episodes' mean of a summary figure; None where no episode has it (time to finish: none finished)."""
    value = row[key]["mean"]
    return None if value is None else float(value)


def _text(value, fmt: str) -> str:
    return "-" if value is None else fmt.format(value)


def sweep(track, checkpoints: list[str], settings: list[str], densities, episodes: int, seed: int,
          max_steps: int = 20_000) -> list[dict]:
    """One row per (policy, setting, density): the expert once, then every checkpoint under every setting."""
    from hwysim.eval_protocol import evaluate_policies

    rows = []
    runs = [(["expert"], "-", None)] + [(checkpoints, text, parse_setting(text)) for text in settings]
    for policies, text, decision in runs:
        result = evaluate_policies(track, policies, densities, episodes, seed, max_steps,
                                   n_envs=len(densities) * episodes, decision=decision, progress=False)["json"]
        agreement = {(a["policy"], a["density"]): a for a in result["agreement"]}
        order = {label: k for k, label in enumerate(result["config"]["labels"])}
        for s in sorted(result["summary"], key=lambda s: (order[s["policy"]], s["density"])):
            a = agreement.get((s["policy"], s["density"]), {})
            rows.append({"policy": s["policy"], "setting": text, "density": s["density"],
                         "lane_changes": _mean(s, "left_lane_changes") + _mean(s, "right_lane_changes"),
                         "ta_failures": _mean(s, "ta_failures"), "completed": _mean(s, "completed"),
                         "time_to_finish_s": _mean(s, "time_to_finish_s"),
                         "keep_right_violation_share": _mean(s, "keep_right_violation_share"),
                         "right_passes": _mean(s, "right_passes"),
                         "ego_fault_collisions": _mean(s, "ego_fault") * s["episodes"],
                         "event_f1": a.get("both_f1"), "episodes": s["episodes"]})
    return rows


def format_rows(rows: list[dict]) -> str:
    lines = ["| policy | setting | density (veh/km) | lane changes / ep | failed requests / ep | completed "
             "| time to finish (s) | keep-right violation share | right passes / ep | event F1 "
             "| ego-fault collisions |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['setting']} | {r['density']:g} | {r['lane_changes']:.1f} | "
                     f"{r['ta_failures']:.1f} | {r['completed']:.0%} | {_text(r['time_to_finish_s'], '{:.1f}')} | "
                     f"{r['keep_right_violation_share']:.3f} | {r['right_passes']:.2f} | "
                     f"{_text(r['event_f1'], '{:.3f}')} | "
                     f"{r['ego_fault_collisions']:g} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from hwysim.commands.eval import parse_densities
    from hwysim.track import load_track

    p = argparse.ArgumentParser(prog="python -m planner.diagnostics.closed_loop_sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", action="append", required=True, help="[NAME=]PATH, repeatable")
    p.add_argument("--setting", action="append", default=None, help="'argmax', 'default' or KEY=VALUE,... (repeatable)")
    p.add_argument("--track", default="train", help="built-in track or TOML file; not 'eval' (default: train)")
    p.add_argument("--densities", default="5,15,25")
    p.add_argument("--episodes", type=int, default=6, help="episodes per density (default: 6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=20_000, help="step budget per episode (default: 20000)")
    p.add_argument("--out", default=None, help="also write the rows as JSON")
    args = p.parse_args(argv)
    try:
        if args.track == "eval":
            raise ConfigError("--track eval: decision settings are tuned where the evaluation track is never seen; "
                              "use the train track or your own")
        if args.episodes < 1 or args.max_steps < 1:
            raise ConfigError(f"--episodes and --max-steps must be >= 1, got {args.episodes} and {args.max_steps}")
        settings = args.setting or ["argmax"]
        for text in settings:
            parse_setting(text)  # refuse a bad setting before any episode runs
        rows = sweep(load_track(args.track), args.checkpoint, settings, parse_densities(args.densities),
                     args.episodes, args.seed, args.max_steps)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(format_rows(rows))
    if args.out:
        write_text_atomic(args.out, json.dumps({"track": args.track, "episodes_per_density": args.episodes,
                                                "seed": args.seed, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
