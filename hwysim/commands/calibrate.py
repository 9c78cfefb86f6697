"""`hwysim calibrate`: the change-logit bias that brings a model's lane changes to the expert's, found in closed
loop on a training track (planner/calibration.py); the flags to evaluate with it are printed and stored."""
from __future__ import annotations

import shlex
import sys

from hwysim.commands.checks import check_model_inputs, make_out_dir
from hwysim.commands.decision_flags import add_decision_flags, decision_settings
from hwysim.errors import ConfigError

BIAS_FLAGS = ("decision_bias_left", "decision_bias_right", "decision_bias_from")  # what it searches


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="tune a model's change-logit bias to the expert's lane-change rate "
                                         "(closed loop, training track)")
    p.add_argument("--checkpoint", required=True, help="the trained model (RUN/best.pt)")
    p.add_argument("--out", default="calibration", help="folder for calibration.json and table.md "
                                                        "(default: calibration)")
    p.add_argument("--track", default="train", help="built-in track or TOML file; not 'eval' (default: train)")
    p.add_argument("--densities", default="5,15,25", help="comma-separated vehicles/km (default: 5,15,25)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per density and candidate (default: 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes, the same for every candidate "
                                                      "(default: 0)")
    p.add_argument("--max-steps", type=int, default=20_000, help="step budget per episode (default: 20000)")
    p.add_argument("--target-ratio", type=float, default=1.0,
                   help="the model's lane changes / the expert's to reach, densities pooled (default: 1.0)")
    p.add_argument("--min-bias", type=float, default=-3.0, help="the most negative bias tried (default: -3)")
    p.add_argument("--rounds", type=int, default=5, help="halvings of the bias bracket (default: 5)")
    p.add_argument("--decision-period", type=float, default=0.1, help="model decision period, s (default: 0.1)")
    add_decision_flags(p, skip=BIAS_FLAGS)
    p.add_argument("--no-progress", action="store_true", help="no line per candidate")
    p.set_defaults(run=run)


def run(args) -> int:
    from hwysim.commands.eval import parse_densities
    from hwysim.track import load_track
    from planner.calibration import calibrate_bias, write_calibration

    if args.track == "eval":
        raise ConfigError("--track eval: the bias is tuned where the evaluation track is never seen; use the train "
                          "track or your own")
    densities = parse_densities(args.densities)
    track = load_track(args.track)
    check_model_inputs(args.checkpoint, "cpu")  # ranges and the file's existence: checks.py, before this runs
    out = make_out_dir(args.out)

    def report(row) -> None:
        if not args.no_progress:
            print(f"bias {row['bias']:+.4g}: {row['lane_changes']:.2f} lane changes per episode, "
                  f"{row['ratio']:.2f}x the expert's", file=sys.stderr, flush=True)

    result = calibrate_bias(track, args.checkpoint, decision_settings(args), densities, args.episodes, args.seed,
                            args.max_steps, args.target_ratio, args.min_bias, args.rounds,
                            decision_period=args.decision_period, on_candidate=report)
    table = write_calibration(out, result, args.decision_period)
    print(table + "\n")
    chosen = next(c for c in result["candidates"] if c["bias"] == result["bias"])
    verdict = "" if result["reached"] else f" (target {args.target_ratio:g} not reached at --min-bias)"
    print(f"bias {result['bias']:+.4g}: lane changes {chosen['ratio']:.2f}x the expert's on {track.name}{verdict}; "
          f"{out / 'calibration.json'}")
    print(f"evaluate with: hwysim eval --checkpoint {shlex.quote(args.checkpoint)} {result['eval_flags']}")
    return 0
