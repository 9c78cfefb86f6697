"""`hwysim calibrate`: the change-logit bias that brings a model's lane changes to the expert's, found in closed
loop on a training track (planner/calibration.py); the flags to evaluate with it are printed and stored. With
several --decision-hold values, each is calibrated and the hold whose time to finish, relative to the
expert's, is lowest at its worst density is kept."""
from __future__ import annotations

import argparse
import shlex
import sys

from hwysim.commands.checks import check_model_inputs, make_out_dir
from hwysim.commands.decision_flags import add_decision_flags, decision_settings
from hwysim.errors import ConfigError

BIAS_FLAGS = ("decision_bias_left", "decision_bias_right", "decision_bias_from")  # what it searches
HOLD_HELP = ("K or K1,K2,...: the decision layer's hold (as in hwysim eval); with several, each is calibrated on "
             "the same episodes and the one whose time to finish relative to the expert's is lowest at its worst "
             "density is kept (default: 5)")


class HoldList(argparse.Action):
    """--decision-hold K[,K...]: the list in args.decision_holds, its first value in args.decision_hold (the
    layer's hold everywhere else, so decision_settings reads this command's flags as it reads eval's). The range
    is checked in checks.py."""

    def __call__(self, parser, namespace, text, option_string=None):
        try:
            holds = [int(part) for part in text.split(",")]
        except ValueError:
            raise argparse.ArgumentError(self, f"not an integer or comma-separated integers: {text!r}") from None
        if len(set(holds)) != len(holds):
            raise argparse.ArgumentError(self, f"a hold given twice: {text!r}")
        namespace.decision_holds, namespace.decision_hold = holds, holds[0]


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
    p.add_argument("--max-bias", type=float, default=0.0,
                   help="the largest positive bias tried when the model's rate is under the target at bias 0 "
                        "(default: 0: a bias never raises the rate)")
    p.add_argument("--rounds", type=int, default=5, help="halvings of the bias bracket (default: 5)")
    p.add_argument("--decision-period", type=float, default=0.1, help="model decision period, s (default: 0.1)")
    add_decision_flags(p, skip=(*BIAS_FLAGS, "decision_hold"))
    p.add_argument("--decision-hold", dest="decision_hold", action=HoldList, default=5, metavar="K[,K...]",
                   help=HOLD_HELP)
    p.set_defaults(decision_holds=None)
    p.add_argument("--no-progress", action="store_true", help="no line per candidate")
    p.set_defaults(run=run)


def run(args) -> int:
    from hwysim.commands.eval import parse_densities
    from hwysim.track import load_track
    from planner.calibration import calibrate_holds, write_calibration

    if args.track == "eval":
        raise ConfigError("--track eval: the bias is tuned where the evaluation track is never seen; use the train "
                          "track or your own")
    densities = parse_densities(args.densities)
    track = load_track(args.track)
    check_model_inputs(args.checkpoint, "cpu")  # ranges and the file's existence: checks.py, before this runs
    out = make_out_dir(args.out)

    holds = args.decision_holds or [args.decision_hold]
    base = decision_settings(args)

    def report(row, hold) -> None:
        if not args.no_progress:
            print(f"hold {hold}, bias {row['bias']:+.4g}: {row['lane_changes']:.2f} lane changes per episode, "
                  f"{row['ratio']:.2f}x the expert's", file=sys.stderr, flush=True)

    result = calibrate_holds(track, args.checkpoint, base, holds, densities, args.episodes, args.seed,
                             args.max_steps, args.target_ratio, args.min_bias, args.rounds,
                             decision_period=args.decision_period, on_candidate=report, max_bias=args.max_bias)
    table = write_calibration(out, result, args.decision_period)
    print(table + "\n")
    chosen = next(c for c in result["candidates"] if c["bias"] == result["bias"])
    verdict = "" if result["reached"] else f" (target {args.target_ratio:g} not reached at --min-bias)"
    hold = f"hold {result['decision']['hold']} (kept from {', '.join(map(str, holds))}), " if len(holds) > 1 else ""
    print(f"{hold}bias {result['bias']:+.4g}: lane changes {chosen['ratio']:.2f}x the expert's on {track.name}"
          f"{verdict}; {out / 'calibration.json'}")
    print(f"evaluate with: hwysim eval --checkpoint {shlex.quote(args.checkpoint)} {result['eval_flags']}")
    return 0
