"""`hwysim eval`: closed-loop evaluation on the unseen track, the paper's Table 2 (docs/concepts/evaluation.md)."""
from __future__ import annotations

from pathlib import Path

from hwysim.commands.checks import check_model_inputs, require_at_least
from hwysim.commands.decision_flags import add_decision_flags, decision_settings
from hwysim.errors import ConfigError
from hwysim.eval_defaults import EVAL_STEPS, split_checkpoint_value


def register(sub) -> None:
    p = sub.add_parser("eval", help="closed-loop evaluation of policies (the paper's Table 2)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]PATH",
                   help="a trained model (repeatable: one row each, labelled NAME or by default "
                        "'<variant> (<run folder>/<file stem>)'; two rows with one label are refused)")
    p.add_argument("--policy", action="append", default=[],
                   help="built-in policies as reference rows, comma-separated or repeated: expert, keep-lane, mobil, "
                        "left-camper (default when no --checkpoint: expert)")
    p.add_argument("--densities", default="5,15,25", help="comma-separated vehicles/km, 0-60 (default: 5,15,25)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per density (default: 50)")
    p.add_argument("--seed", type=int, default=0, help="seed; every policy drives the same episodes (default: 0)")
    p.add_argument("--track", default="eval", help="built-in track name or TOML file (default: eval)")
    p.add_argument("--max-steps", type=int, default=EVAL_STEPS, help=f"step budget per episode (default: {EVAL_STEPS})")
    p.add_argument("--envs", type=int, default=150,
                   help="parallel environments (default: 150, the default protocol's 3 x 50 episodes in one batch)")
    p.add_argument("--decision-period", type=float, default=0.1, help="model decision period, s (default: 0.1)")
    add_decision_flags(p)
    p.add_argument("--device", default="cpu", help="torch device for models (default: cpu)")
    p.add_argument("--out", default="eval-results", help="directory for table.md and results.json")
    p.add_argument("--rrd", type=int, default=0, metavar="N",
                   help="also record the first N episodes of every policy and density as .rrd files")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def parse_densities(text: str) -> list[float]:
    from hwysim.sim import check_density  # lazy: hwysim.sim loads numba; `hwysim --help` must not

    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ConfigError(f"--densities must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise ConfigError("--densities needs at least one value")
    return [check_density(v, "--densities") for v in values]


def run(args) -> int:
    from hwysim.eval_protocol import evaluate_into, parse_policy_names, policy_rows  # lazy: numba (and torch)
    from hwysim.track import load_track

    densities = parse_densities(args.densities)
    require_at_least(args, 1, "episodes", "envs", "max_steps")
    require_at_least(args, 0, "seed", "rrd")
    track = load_track(args.track)
    policies = parse_policy_names(args.policy) + list(args.checkpoint)
    if not policies:
        policies = ["expert"]
    paths = [split_checkpoint_value(value)[1] for value in args.checkpoint]
    for path in paths:
        if not Path(path).is_file():
            raise ConfigError(f"--checkpoint {path}: no such file")
    check_model_inputs(paths, args.device)  # every input is good before --out is created
    policy_rows(policies)  # and no two rows share a label (they would pool their episodes into one row)
    evaluate_into(args.out, track, policies, densities, args.episodes, args.seed, args.max_steps, args.envs,
                  decision_period=args.decision_period, device=args.device, decision=decision_settings(args),
                  rrd=args.rrd, progress=not args.no_progress)
    return 0
